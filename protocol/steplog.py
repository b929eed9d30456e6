"""The step log: the one data format every tool reads and writes, and the real robot records.

A CSV file with a header, one row per executed step of one axis. The first nine columns are the
contract (names and meaning never change); more columns may follow and readers must ignore the
ones they do not know. The value columns keep their `_mm` names on both axes but hold the row's
*machine unit*: millimetres on a translation row, degrees on a rotation row (`cmd_mm` of a
rotation row is a commanded rotation in degrees, `master_v_mm_s` in degrees per second):

    run              run id or label (e.g. 12, r00, trial-3); runs in order of first appearance
    step             step index within the run, from 0
    t_s              step start time, seconds from the run's start
    master_mm        master (knob) position after the step, mm
    cmd_mm           commanded displacement, mm, signed
    master_v_mm_s    master velocity during the step, mm/s, signed
    sent_mm          displacement sent to the drive after compensation, mm, signed
    slave_before_mm  measured slave position before the step, mm
    slave_after_mm   measured slave position after the step, mm

Extra columns written by the master daemon: seq, status, reason, target_mm, move_ms, total_ms,
rtt_ms, force_n, and the tracking lag: lag_ms (from the hand reaching the step's target to the
slave's ack of it, in the master's clock — see protocol/tracking.py) and trail_mm (hand minus
slave position when the ack arrived, mm).

The axis columns, after those: `axis` ("translation" | "rotation"), `unit` ("mm" | "deg", the
axis's machine unit) and `combined` (1 when the step moved both axes: it is then two rows, one
per axis, with the same `seq`; else 0). A log without an `axis` column, or a row with it empty,
is translation. `read_steplog(..., axis=...)` returns one axis's rows (translation by default,
so a reader that knows one axis reads a mixed log unchanged).

Event rows: a row whose `status` is in `EVENT_STATUSES` records something that happened between
steps, not a step. `LINK_DOWN`: a link outage; `t_s` when it began, `reason` how it ended
(RESUMED, SLAVE_RESTARTED, GAVE_UP, SHUTDOWN), `cmd_mm` the master travel it cost (never executed),
`total_ms` its length. `read_steplog` returns step rows only unless asked for events.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

REQUIRED_COLUMNS = (
    "run",
    "step",
    "t_s",
    "master_mm",
    "cmd_mm",
    "master_v_mm_s",
    "sent_mm",
    "slave_before_mm",
    "slave_after_mm",
)
EXTRA_COLUMNS = (
    "seq",
    "status",
    "reason",
    "target_mm",
    "move_ms",
    "total_ms",
    "rtt_ms",
    "force_n",
    "lag_ms",
    "trail_mm",
)
AXIS_COLUMNS = ("axis", "unit", "combined")
COLUMNS = REQUIRED_COLUMNS + EXTRA_COLUMNS + AXIS_COLUMNS
TRANSLATION = "translation"
ROTATION = "rotation"
#: each axis's machine unit (protocol/messages.py): what its rows' value columns hold, and what
#: its plant's parameters do (firmware_shims/world/plant)
AXIS_UNITS: dict[str, str] = {TRANSLATION: "mm", ROTATION: "deg"}
LINK_DOWN = "LINK_DOWN"
EVENT_STATUSES = (LINK_DOWN,)


class StepLogError(ValueError):
    """A step log that cannot be read: names the file, line and column."""


class StepRow(BaseModel):
    """One row, validated at the file boundary."""

    model_config = ConfigDict(frozen=True, extra="allow", allow_inf_nan=False)
    run: int = Field(ge=0)
    step: int = Field(ge=0)
    t_s: float = Field(ge=0.0)
    master_mm: float
    cmd_mm: float
    master_v_mm_s: float
    sent_mm: float
    slave_before_mm: float
    slave_after_mm: float


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(round(value, 9)) if math.isfinite(value) else ""
    return str(value)


class StepLogWriter:
    """Appends rows and flushes each one, so a crash loses at most the row being written."""

    def __init__(self, path: str | os.PathLike[str], columns: Iterable[str] = COLUMNS) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        missing = [c for c in REQUIRED_COLUMNS if c not in self.columns]
        if missing:
            raise ValueError(f"step log needs columns {missing}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._file)
        self._csv.writerow(self.columns)
        self._file.flush()
        self.rows = 0

    def write(self, row: dict[str, Any]) -> None:
        """One row; a row that does not name its axis is translation (mm, not combined)."""
        StepRow.model_validate({k: row[k] for k in REQUIRED_COLUMNS})
        given = {k: v for k, v in row.items() if v is not None and v != ""}
        row = {**axis_fields(row.get("axis"), bool(row.get("combined"))), **given}
        if row["unit"] != AXIS_UNITS.get(row["axis"]):
            raise ValueError(f"step log row: axis {row['axis']!r} with unit {row['unit']!r}")
        self._csv.writerow([_fmt(row.get(c)) for c in self.columns])
        self._file.flush()
        self.rows += 1

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> StepLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def axis_fields(axis: str | None, combined: bool = False) -> dict[str, Any]:
    """The axis columns of a row of `axis` (None: translation)."""
    name = axis or TRANSLATION
    if name not in AXIS_UNITS:
        raise ValueError(f"step log axis {name!r}: expected one of {sorted(AXIS_UNITS)}")
    return {"axis": name, "unit": AXIS_UNITS[name], "combined": int(combined)}


def write_steplog(path: str | os.PathLike[str], columns: dict[str, Any]) -> None:
    """Write whole columns (arrays or lists of equal length) at once: used by generators."""
    names = list(columns)
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        raise ValueError(f"step log needs columns {missing}")
    n = len(columns[names[0]])
    with Path(path).open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(names)
        cols = [np.asarray(columns[c]).tolist() for c in names]
        for i in range(n):
            w.writerow([_fmt(col[i]) for col in cols])


def _iter_rows(text: Iterable[str], source: str) -> Iterator[dict[str, str]]:
    reader = csv.DictReader(text)
    if reader.fieldnames is None:
        raise StepLogError(f"{source}: empty file (no header)")
    missing = [c for c in REQUIRED_COLUMNS if c not in reader.fieldnames]
    if missing:
        raise StepLogError(f"{source}: missing columns {missing}")
    yield from reader


def _check_row(row: dict[str, str], where: str) -> None:
    """The required columns of one row: `run` any non-empty label, `step` an integer ≥ 0,
    `t_s` a finite number ≥ 0, the rest finite numbers. Raises one line naming the column."""
    for col in REQUIRED_COLUMNS:
        value = row[col]
        bad = ""
        if value is None or value.strip() == "":
            bad = "is empty"
        elif col == "step":
            try:
                if int(value) < 0:
                    bad = "is negative"
            except ValueError:
                bad = "is not an integer"
        elif col != "run":
            try:
                x = float(value)
            except ValueError:
                bad = "is not a number"
            else:
                if not math.isfinite(x):
                    bad = "is not finite"
                elif col == "t_s" and x < 0:
                    bad = "is negative"
        if bad:
            raise StepLogError(f"{where}, column {col}: value {value!r} {bad}")
    axis = (row.get("axis") or "").strip() or TRANSLATION
    checks = (
        ("axis", axis in AXIS_UNITS, f"is not one of {sorted(AXIS_UNITS)}"),
        (
            "unit",
            (row.get("unit") or "").strip() in ("", AXIS_UNITS.get(axis)),
            f"is not the {axis} axis's unit {AXIS_UNITS.get(axis)!r}",
        ),
        ("combined", _flag((row.get("combined") or "").strip()), "is not 0 or 1"),
    )
    for col, ok, why in checks:
        if not ok:
            raise StepLogError(f"{where}, column {col}: value {row.get(col)!r} {why}")


def _flag(value: str) -> bool:
    """An empty cell, or 0 or 1 (also as a float, as a merged log may write it)."""
    try:
        return value == "" or float(value) in (0.0, 1.0)
    except ValueError:
        return False


def _run_column(values: list[str]) -> np.ndarray:
    """Run labels: int64 when every label is an integer (as the daemons write), else strings."""
    try:
        return np.array([int(v) for v in values], dtype=np.int64)
    except ValueError:
        return np.array([v.strip() for v in values], dtype=str)


def _names(axis: str) -> tuple[str, ...]:
    """How a row of `axis` may say so (translation: also by saying nothing)."""
    return (axis, "") if axis == TRANSLATION else (axis,)


def read_steplog(
    source: str | os.PathLike[str] | io.TextIOBase,
    *,
    events: bool = False,
    axis: str | None = TRANSLATION,
) -> dict[str, np.ndarray]:
    """Read a step log into columns: `run` int64 (or str when the file labels its runs, e.g.
    `r00`; runs keep their order of first appearance), int64 for step, float64 for the
    required numeric columns, float64 (NaN for empty) for numeric extras, str for the rest.
    Event rows (see above) only with `events=True`. The rows of `axis` only (a row that does
    not name one is translation); `axis=None`: every axis's rows.

    Any problem is one `StepLogError` line naming the file, the row (data rows from 1, and the
    file's line), the column and the value."""
    if axis is not None and axis not in AXIS_UNITS:
        raise ValueError(f"axis {axis!r}: expected one of {sorted(AXIS_UNITS)}")
    if isinstance(source, io.TextIOBase):
        name, handle, close = "<stream>", source, False
    else:
        name, close = str(source), True
        try:
            handle = open(source, newline="", encoding="utf-8")  # noqa: SIM115 - closed below
        except OSError as exc:
            raise StepLogError(f"{name}: cannot read the step log: {exc.strerror}") from exc
    try:
        raw: dict[str, list[str]] = {}
        for row_no, row in enumerate(_iter_rows(handle, name), start=1):
            where = f"{name}: row {row_no} (line {row_no + 1})"
            if None in row:
                raise StepLogError(f"{where}: more fields than header columns")
            _check_row(row, where)
            for key, value in row.items():
                raw.setdefault(key, []).append(value if value is not None else "")
    except UnicodeDecodeError as exc:
        raise StepLogError(f"{name}: not a text (UTF-8) file: {exc.reason}") from exc
    except csv.Error as exc:
        raise StepLogError(f"{name}: not a CSV step log: {exc}") from exc
    except OSError as exc:
        raise StepLogError(f"{name}: cannot read the step log: {exc}") from exc
    finally:
        if close:
            handle.close()
    n = len(raw.get("run", []))
    keep = [
        i
        for i in range(n)
        if (events or "status" not in raw or raw["status"][i] not in EVENT_STATUSES)
        and (axis is None or (raw["axis"][i].strip() if "axis" in raw else "") in _names(axis))
    ]
    if len(keep) < n:
        raw = {k: [v[i] for i in keep] for k, v in raw.items()} if keep else {}
    out: dict[str, np.ndarray] = {}
    for key, values in raw.items():
        if key == "run":
            out[key] = _run_column(values)
            continue
        if key == "combined":  # checked 0 or 1 (or empty: not combined)
            out[key] = np.array([int(float(v)) if v else 0 for v in values], dtype=np.int64)
            continue
        if key in ("step", "seq"):
            try:
                out[key] = np.array([int(v) if v else -1 for v in values], dtype=np.int64)
                continue
            except ValueError:
                pass
        try:
            out[key] = np.array([float(v) if v != "" else np.nan for v in values])
        except ValueError:
            out[key] = np.array(values, dtype=object)
    if not raw:
        out = {
            c: np.array([], dtype=np.int64 if c in ("run", "step") else float)
            for c in REQUIRED_COLUMNS
        }
    return out
