"""The master's last steps as `rcs watch` and `rcs status --master` show them: the master's
status rows are one per axis a step moved (`master_daemon.status_report.StatusRecorder`, as in
the step log), each saying its axis and unit; a combined step (both axes at once, one `seq`) is
two such rows and is shown as ONE step with both parts."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class Part:
    """One axis's share of a step, in that axis's unit."""

    axis: str
    unit: str
    status: str  # "DONE", or "REJECTED/OUT_OF_LIMITS" …
    cmd: Any
    slave: Any
    err: Any  # slave displacement − command; None unless DONE


@dataclass(frozen=True, slots=True)
class StepView:
    seq: Any
    combined: bool
    parts: tuple[Part, ...]
    rtt_ms: Any
    lag_ms: Any

    @property
    def axis(self) -> str:
        return "both" if self.combined else self.parts[0].axis

    @property
    def status(self) -> str:
        """The parts' statuses, once when they agree."""
        return " / ".join(dict.fromkeys(p.status for p in self.parts))

    @property
    def done(self) -> bool:
        return all(p.status == "DONE" for p in self.parts)


def _status(row: dict[str, Any]) -> str:
    status = str(row.get("status", "?"))
    if row.get("reason") not in (None, "", "NONE"):
        status += f"/{row['reason']}"
    return status


def _latest(a: Any, b: Any) -> Any:
    """Of two parts' times, the larger known one (the step ended when both had)."""
    known = [v for v in (a, b) if isinstance(v, int | float) and math.isfinite(v)]
    return max(known) if known else a


def step_views(rows: list[dict[str, Any]]) -> list[StepView]:
    """The rows grouped into steps, oldest first: a row of a combined step joins the step
    before it when that is the same combined step (same `seq`); a row without an axis is the
    translation's (a master that predates the axis columns). The frame's room cuts the oldest
    rows first: a combined step whose first part it cut is left out, not shown as half."""
    out: list[StepView] = []
    for row in rows:
        axis = str(row.get("axis") or "translation")
        part = Part(
            axis=axis,
            unit=str(row.get("unit") or ("deg" if axis == "rotation" else "mm")),
            status=_status(row),
            cmd=row.get("cmd_mm"),
            slave=row.get("slave_mm"),
            err=row.get("err_mm"),
        )
        combined = bool(row.get("combined"))
        last = out[-1] if out else None
        if (
            combined
            and last is not None
            and last.combined
            and last.seq == row.get("seq")
            and axis not in {p.axis for p in last.parts}
        ):
            out[-1] = StepView(
                last.seq,
                True,
                (*last.parts, part),
                _latest(last.rtt_ms, row.get("rtt_ms")),
                _latest(last.lag_ms, row.get("lag_ms")),
            )
            continue
        rtt_ms, lag_ms = row.get("rtt_ms"), row.get("lag_ms")
        out.append(StepView(row.get("seq"), combined, (part,), rtt_ms, lag_ms))
    if out and out[0].combined and len(out[0].parts) == 1 and len(out) > 1:
        out.pop(0)
    return out
