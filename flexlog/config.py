"""The one YAML config loader of every CLI and config file (scenarios, data generation, training, trials).

    config = load_typed(TrainConfig, file="train.yaml", text="{log: {epochs: 2}}", error=ValueError)

Defaults, then `file`, then `text` (YAML) on top, through Drake's typed loader (`pydrake.common.yaml`), so that
the config classes stay plain dataclasses. Every failure is one `error` whose message names the file and the
key: a missing file, a YAML syntax error (with its line), a key the schema lacks (by its full dotted path, with
the known keys beside it), a value of the wrong type. No code runs from the file: PyYAML's safe loader only.
"""

import dataclasses
import typing
from pathlib import Path
from typing import TypeVar

import yaml
from pydrake.common.yaml import yaml_load_typed

T = TypeVar("T")


def load_typed(schema: type[T], file: str | Path | None = None, text: str | None = None, defaults: T | None = None,
               child_name: str | None = None, error: type[Exception] = ValueError, what: str = "config",
               moved: dict[str, str] | None = None) -> T:
    """`defaults` (or `schema()`) updated by the YAML of `file` (its `child_name` entry, when given) and then of
    `text`. Raises `error` naming `what`, the file and the offending key; `moved`: top-level keys that moved (old
    key -> new dotted path), named with their new place."""
    config = defaults if defaults is not None else schema()
    sources = []
    if file is not None:
        path = Path(file)
        if not path.is_file():
            raise error(f"{what} file not found: {path}")
        try:
            sources.append((path.read_text(), str(path), child_name))
        except (OSError, UnicodeDecodeError) as e:
            raise error(f"{what} file {path} cannot be read: {e}") from e
    if text:
        sources.append((text, f"{what} text", None))
    for source, where, child in sources:
        data = _parse(source, where, error)
        if child is not None:
            if not isinstance(data, dict) or child not in data:
                known = [k for k in data if not str(k).startswith("_")] if isinstance(data, dict) else []
                raise error(f"no {what} named {child!r} in {where}; available: {known}")
            data = data[child]
        if data is None:
            continue
        if not isinstance(data, dict):
            raise error(f"{where}: a {what} is a YAML mapping of keys, got {type(data).__name__} {data!r}")
        renamed = [k for k in moved or {} if k in data]
        if renamed:
            raise error(f"{where}: " + "; ".join(f"`{k}` is now `{moved[k]}`" for k in renamed))
        unknown = unknown_keys(data, schema)
        if unknown:
            raise error(f"{where}: unknown key(s) " + "; ".join(unknown))
        try:
            config = yaml_load_typed(schema=schema, data=source, child_name=child, defaults=config)
        except Exception as e:
            key = _failing_key(schema, data, config)  # Drake's loader does not always name it
            raise error(f"{where}: {'`' + key + '`: ' if key else ''}{e}") from e
    return config


def _failing_key(schema, data: dict, defaults, prefix: str = "") -> str:
    """The dotted path of the first key of `data` whose value the typed loader refuses on its own ("" if none)."""
    types = typing.get_type_hints(schema)
    for key, value in data.items():
        nested = _dataclass_of(types.get(key))
        if nested is not None and isinstance(value, dict):
            found = _failing_key(nested, value, getattr(defaults, key), f"{prefix}{key}.")
            if found:
                return found
            continue
        try:
            yaml_load_typed(schema=schema, data=yaml.safe_dump({key: value}), defaults=defaults)
        except Exception:
            return f"{prefix}{key}"
    return ""


def _parse(text: str, where: str, error: type[Exception]):
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e)
        raise error(f"{where}: not valid YAML{at}: {problem}") from e


def unknown_keys(data, schema, prefix: str = "") -> list[str]:
    """'`path` (known: ...)' for each key of the mapping `data` that is not a field of the dataclass `schema`,
    looking into nested dataclass fields (Drake's loader names only the last part of the path)."""
    if not isinstance(data, dict) or not dataclasses.is_dataclass(schema):
        return []
    types = typing.get_type_hints(schema)
    found = []
    for key, value in data.items():
        if key not in types:
            found.append(f"`{prefix}{key}` (known: {', '.join(types)})")
        else:
            found += unknown_keys(value, _dataclass_of(types[key]), f"{prefix}{key}.")
    return found


def _dataclass_of(hint):
    """The dataclass inside a type hint (itself, or the one member of an Optional / union that is one)."""
    if dataclasses.is_dataclass(hint):
        return hint
    members = [a for a in typing.get_args(hint) if dataclasses.is_dataclass(a)]
    return members[0] if len(members) == 1 else None


def check_workers(workers, force: bool = False, what: str = "--workers") -> int:
    """`workers` as an int in [1, this machine's CPU count] (above it only with `force`), or ValueError naming
    `what`: more processes than cores only slow every one of them, and each holds its own simulator and model."""
    import os

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"{what} must be an integer >= 1, got {workers!r}")
    cores = os.cpu_count() or 1
    if workers > cores and not force:
        raise ValueError(f"{what} {workers} exceeds this machine's {cores} CPU cores; pass --force_workers to start "
                         "that many processes anyway")
    return workers


class OutFolderError(ValueError):
    """An output folder that cannot take this run: a file, or one written by a different config."""


def check_out_folder(out, what: str = "--out") -> Path:
    """`out` as a Path, or OutFolderError naming `what` when it exists and is not a folder (checked before anything
    is written there)."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise OutFolderError(f"{what} {path} is a file, not a folder: name a folder")
    return path
