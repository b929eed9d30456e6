"""Figures of a set of runs: per-step final error (the slave's displacement minus the
command, the paper's "final error per step"), position error along the stroke, and the
end-of-stroke error."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from tools.inprocess import RunTrace


def summarize(traces: Sequence[RunTrace]) -> dict[str, Any]:
    step = np.concatenate([np.abs(t.step_error_mm) for t in traces])
    pos = np.concatenate([np.abs(t.position_error_mm) for t in traces])
    end = np.array([abs(t.position_error_mm[-1]) for t in traces])
    corr = np.concatenate([np.abs(t.sent_mm - t.cmd_mm) for t in traces])
    return {
        "runs_n": len(traces),
        "steps_n": int(step.size),
        "step_error_min_mm": float(step.min()),
        "step_error_median_mm": float(np.median(step)),
        "step_error_max_mm": float(step.max()),
        "position_error_median_mm": float(np.median(pos)),
        "position_error_max_mm": float(pos.max()),
        "end_error_min_mm": float(end.min()),
        "end_error_median_mm": float(np.median(end)),
        "end_error_max_mm": float(end.max()),
        "correction_max_mm": float(corr.max()),
    }
