"""The one typed YAML loader behind every config: defaults, file, text; errors name the file, the line and the key."""

from dataclasses import dataclass, field

import pytest

from flexlog.config import load_typed, unknown_keys


@dataclass
class Inner:
    rate: float = 1.0
    names: list[str] = field(default_factory=list)


@dataclass
class Outer:
    count: int = 2
    inner: Inner = field(default_factory=Inner)


class MyError(ValueError):
    pass


def test_defaults_then_file_then_text(tmp_path):
    file = tmp_path / "c.yaml"
    file.write_text("count: 5\ninner: {rate: 0.5}\n")
    config = load_typed(Outer, file=file, text="{inner: {names: [a, b]}}")
    assert (config.count, config.inner.rate, config.inner.names) == (5, 0.5, ["a", "b"])
    assert load_typed(Outer) == Outer()
    assert load_typed(Outer, text="") == Outer()


def test_a_named_entry_of_a_file(tmp_path):
    file = tmp_path / "many.yaml"
    file.write_text("small: {count: 1}\nlarge: {count: 9}\n")
    assert load_typed(Outer, file=file, child_name="large").count == 9
    with pytest.raises(MyError, match="no thing named 'medium' in .*many.yaml; available: \\['small', 'large'\\]"):
        load_typed(Outer, file=file, child_name="medium", error=MyError, what="thing")


@pytest.mark.parametrize("text, message", [
    ("count: [1, 2\n", r"config text: not valid YAML at line 2"),
    ("inner: {rat: 2}", r"unknown key\(s\) `inner.rat` \(known: rate, names\)"),
    ("cont: 3", r"unknown key\(s\) `cont` \(known: count, inner\)"),
    ("count: many", r"config text: `count`: .*many"),
    ("inner: {rate: fast}", r"config text: `inner.rate`: .*fast"),
    ("- 1\n- 2\n", r"a config is a YAML mapping of keys, got list"),
])
def test_bad_text_names_what_is_wrong(text, message):
    with pytest.raises(MyError, match=message):
        load_typed(Outer, text=text, error=MyError)


def test_bad_files_are_named(tmp_path):
    with pytest.raises(MyError, match="config file not found: .*missing.yaml"):
        load_typed(Outer, file=tmp_path / "missing.yaml", error=MyError)
    broken = tmp_path / "broken.yaml"
    broken.write_text("count: 1\ninner: {rate: 1.0\n")
    with pytest.raises(MyError, match="broken.yaml: not valid YAML at line 3"):
        load_typed(Outer, file=broken, error=MyError)
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xff\xfe\x00count")
    with pytest.raises(MyError, match="binary.yaml"):
        load_typed(Outer, file=binary, error=MyError)


def test_no_code_runs_from_a_file(tmp_path):
    evil = tmp_path / "evil.yaml"
    evil.write_text("count: !!python/object/apply:os.system ['touch pwned']\n")
    with pytest.raises(MyError, match="not valid YAML"):
        load_typed(Outer, file=evil, error=MyError)
    assert not (tmp_path / "pwned").exists()


def test_unknown_keys_follow_nested_dataclasses():
    assert unknown_keys({"count": 1, "inner": {"rate": 1, "nme": 2}}, Outer) == ["`inner.nme` (known: rate, names)"]
    assert unknown_keys({"count": 1}, Outer) == []


def test_workers_are_bounded_by_the_cores(monkeypatch, tmp_path):
    import os

    from flexlog.config import check_workers

    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    assert check_workers(4) == 4 and check_workers(9, force=True) == 9
    for bad, message in ((1000, "exceeds this machine's 4 CPU cores; pass --force_workers"), (0, ">= 1"),
                         (2.5, "integer"), (True, "integer")):
        with pytest.raises(ValueError, match=message):
            check_workers(bad)
    from experiments.trials.__main__ import main

    out = tmp_path / "run"
    assert main(["--out", str(out), "--workers", "1000", "--no_progress"]) == 2
    assert not out.exists()  # refused before anything was written
