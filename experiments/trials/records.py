"""The records of a trials run: one JSON line per judged attempt (`AttemptRecord`), then one per scene
(`SceneRecord`), appended to results.jsonl as they happen. Each line carries its `type` and the `format` version.

    for record in read_records(run / "results.jsonl"): ...      # typed
    read_results(run / "results.jsonl")                         # the plain dicts (reports, tools)
"""

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

FORMAT = 2  # 1: the same fields without `format` and `detection_reason`


@dataclass
class AttemptRecord:
    """One judged attempt. grasp: the executed grasp's 17-float GraspNet row (world frame; [] when none was
    chosen); target: the clicked object in Click-and-Grasp (None otherwise), click: its pixel; grasped_object: the
    object nearest the grasp centre before the attempt; contact: the chosen grasp's pad contact test;
    outcome: success / failure with its reason; knocked_off: objects that left the table; robot_contacts: the
    robot's contacts with its surroundings during the attempt."""

    key: str
    detector: str
    setting: str
    scene: int
    seed: int
    attempt: int
    outcome: str
    reason: str = ""
    target: str | None = None
    grasped_object: str | None = None
    grasp: list[float] = field(default_factory=list)
    detection_s: float = 0.0
    planning_s: float = 0.0
    execution_s: float = 0.0
    candidates_tried: int = 0
    contact: dict = field(default_factory=dict)
    knocked_off: list[str] = field(default_factory=list)
    robot_contacts: list[str] = field(default_factory=list)
    sim_time: float = 0.0
    detection_reason: str = ""
    click: list[int] | None = None

    TYPE = "attempt"

    def to_json(self) -> dict:
        data = {"type": self.TYPE, "format": FORMAT, **dataclasses.asdict(self)}
        if data["click"] is None:
            del data["click"]
        return strict_json(data)


@dataclass
class SceneRecord:
    """One finished scene: its objects and outcome counts, why it stopped, what was left where, timings and its
    files; `error` (with `traceback`) when the simulation failed, the other counts then empty."""

    key: str
    detector: str
    setting: str
    scene: int
    seed: int
    objects: int
    attempts: int = 0
    successes: int = 0
    in_bin: int = 0
    off_table: int = 0
    left_on_table: int = 0
    cleared: bool = False
    stop: str = ""
    left_at: dict = field(default_factory=dict)
    sim_time: float = 0.0
    settle_s: float = 0.0
    sim_wall_s: float = 0.0
    spin_limited: int = 0
    object_names: list[str] = field(default_factory=list)
    files: dict = field(default_factory=dict)
    wall_s: float = 0.0
    error: str = ""
    traceback: str = ""

    TYPE = "scene"

    def to_json(self) -> dict:
        data = {"type": self.TYPE, "format": FORMAT, **dataclasses.asdict(self)}
        for name in ("error", "traceback"):
            if not data[name]:
                del data[name]
        return strict_json(data)


RECORD_TYPES = {AttemptRecord.TYPE: AttemptRecord, SceneRecord.TYPE: SceneRecord}


def from_json(data: dict) -> AttemptRecord | SceneRecord:
    """The typed record of one JSON line (format 1 or 2). Raises ValueError naming what is wrong."""
    kind = RECORD_TYPES.get(data.get("type"))
    if kind is None:
        raise ValueError(f"not a trials record: type {data.get('type')!r}")
    version = data.get("format", 1)
    if version > FORMAT:
        raise ValueError(f"record format {version} is newer than this program's ({FORMAT}): update the package")
    names = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(data) - names - {"type", "format"})
    if unknown:
        raise ValueError(f"{data['type']} record with unknown field(s) {unknown}")
    return kind(**{k: v for k, v in data.items() if k in names})


def strict_json(value):
    """The value with NaN and infinities as None (null): strict JSON, which every parser reads."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    return value


class RecordsError(ValueError):
    """A results file that cannot be trusted: a damaged line before the last one."""


def read_results(path: Path) -> list[dict]:
    """The records of results.jsonl as dicts. A torn last line (a crash mid-write) is left out with a warning;
    a damaged line anywhere else raises RecordsError with its line number, since the records after it could not
    be told from a corrupted run."""
    if not Path(path).exists():
        return []
    lines = Path(path).read_text().splitlines()
    records = []
    for number, line in enumerate(lines, start=1):
        try:
            record = json.loads(line)
            if not isinstance(record, dict) or "type" not in record:
                raise ValueError("not a record")
        except ValueError as e:
            if number == len(lines):
                warnings.warn(f"{path}: line {number} is torn (an interrupted write); it is left out", stacklevel=2)
                break
            raise RecordsError(f"{path}: line {number} of {len(lines)} is damaged ({e}); the run cannot be "
                               "resumed from it. Move the file away to start over") from e
        records.append(record)
    return records


def read_records(path: Path) -> list[AttemptRecord | SceneRecord]:
    """The typed records of results.jsonl."""
    return [from_json(r) for r in read_results(path)]


def append(path: Path, record: dict) -> None:
    """One record as one line, flushed: a crash loses at most the line being written."""
    with open(path, "a") as f:
        f.write(json.dumps(record, allow_nan=False) + "\n")
        f.flush()
