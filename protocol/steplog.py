"""The step log: the one data format every tool reads and writes, and the real robot records.

A CSV file with a header, one row per executed step (translation axis). The first nine columns
are the contract (names and meaning never change); more columns may follow and readers must
ignore the ones they do not know:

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

Rows of the second axis: the columns `axis` ("translation" | "rotation"), `unit` ("mm" | "deg")
and `combined` (1: the step moved both axes, a combined step, logged as one row per axis with
the same `seq`). On a rotation row the value columns keep their names but hold degrees (the
row's machine unit). A row without an `axis` is a translation row; `read_steplog` returns one
axis's rows (translation unless asked).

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
    "axis",
    "unit",
    "combined",
)
COLUMNS = REQUIRED_COLUMNS + EXTRA_COLUMNS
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
        StepRow.model_validate({k: row[k] for k in REQUIRED_COLUMNS})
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


def _run_column(values: list[str]) -> np.ndarray:
    """Run labels: int64 when every label is an integer (as the daemons write), else strings."""
    try:
        return np.array([int(v) for v in values], dtype=np.int64)
    except ValueError:
        return np.array([v.strip() for v in values], dtype=str)


def read_steplog(
    source: str | os.PathLike[str] | io.TextIOBase,
    *,
    events: bool = False,
    axis: str | None = "translation",
) -> dict[str, np.ndarray]:
    """Read a step log into columns: `run` int64 (or str when the file labels its runs, e.g.
    `r00`; runs keep their order of first appearance), int64 for step, float64 for the
    required numeric columns, float64 (NaN for empty) for numeric extras, str for the rest.
    Event rows (see above) only with `events=True`.

    Any problem is one `StepLogError` line naming the file, the row (data rows from 1, and the
    file's line), the column and the value."""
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
    if axis is not None and "axis" in raw:  # a row without an axis is a translation row
        keep = [i for i, v in enumerate(raw["axis"]) if (v or "translation") == axis]
        raw = {k: [v[i] for i in keep] for k, v in raw.items()} if keep else {}
    if not events and "status" in raw:
        keep = [i for i, v in enumerate(raw["status"]) if v not in EVENT_STATUSES]
        raw = {k: [v[i] for i in keep] for k, v in raw.items()} if keep else {}
    out: dict[str, np.ndarray] = {}
    for key, values in raw.items():
        if key == "run":
            out[key] = _run_column(values)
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
