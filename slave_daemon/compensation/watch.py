"""Knowing when to calibrate: the slave watches its own compensation.

A learned model predicts what the carriage will do for the step it is sent. On the robot it was
trained on, measured minus predicted stays at the model's noise floor (its test error, recorded
in the artefact). On a robot it does not fit, the residual grows, and the inversion asks for
corrections beyond `max_correction_mm`, which are then held at the bound. Either, sustained
over the recent steps, means the model does not fit this robot: the watch says so once (a
warning log line with the hint to run `rcs calibrate`) and in the status, and says when it fits
again. It never changes what is sent.

`WatchedCompensator` wraps each axis's compensator (the model store's activation swaps the
whole wrapper), so the executor and the compensators need not know about it. Each axis is
judged in its own unit: its log lines and status say which axis, and their figures are named
in its unit (`mean_residual_mm`, `mean_residual_deg`).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
import structlog

from protocol.messages import Axis
from slave_daemon.compensation import Compensator, StepContext

log = structlog.get_logger("slave.compensation.watch")

WINDOW_N = 30  # recent steps judged
MIN_STEPS_N = 15  # before this many, no verdict
RESIDUAL_FACTOR = 3.0  # mean |measured − predicted| above factor × floor + margin: no fit
RESIDUAL_MARGIN_MM = 0.02  # the actuator's own accuracy (±0.02 mm)
BOUNDED_FRACTION = 0.25  # this share of recent steps held at the correction bound: no fit
DEFAULT_FLOOR_MM = 0.01  # when the model records no test error (none, physics)
#: the rotation's margin and default floor (degrees): half the AZD-KD's 0.36° motor step, whose
#: grid a plant without quantisation does not predict, and the example belt's noise (σ 0.03°)
RESIDUAL_MARGIN_DEG = 0.1
DEFAULT_FLOOR_DEG = 0.03
#: per axis: its unit, residual margin and default floor
AXIS_WATCH = {
    Axis.TRANSLATION: ("mm", RESIDUAL_MARGIN_MM, DEFAULT_FLOOR_MM),
    Axis.ROTATION: ("deg", RESIDUAL_MARGIN_DEG, DEFAULT_FLOOR_DEG),
}


def calibrate_hint(axis: Axis) -> str:
    """The command that calibrates `axis`."""
    return f"run `rcs calibrate{'' if axis is Axis.TRANSLATION else ' --axis rotation'}`"


def no_fit_hint(axis: Axis) -> str:
    return f"the compensation model does not fit this robot: {calibrate_hint(axis)}"


HINT = no_fit_hint(Axis.TRANSLATION)


def noise_floor_mm(inner: Compensator, default: float = DEFAULT_FLOOR_MM) -> float:
    """The model's own error on held-out data, from the artefact's training metadata (in the
    axis's unit: the artefact's `_mm` figures hold degrees on a rotation model)."""
    model = getattr(getattr(inner, "predictor", None), "model", None)
    training = getattr(model, "training", None) or {}
    metrics = training.get("metrics", {})
    for key in ("test", "noise_floor"):
        mae = metrics.get(key, {}).get("mae_mm")
        if isinstance(mae, int | float) and math.isfinite(mae) and mae > 0:
            return float(mae)
    return default


class CompensationWatch:
    """Rolling residuals and bound hits of one axis's compensator (in the axis's unit, the
    `_mm` attributes hold degrees on rotation); `state` is "fits", "no_fit" or "warming_up"."""

    def __init__(self, model_id: str, floor_mm: float, axis: Axis = Axis.TRANSLATION) -> None:
        self.model_id = model_id
        self.floor_mm = floor_mm
        self.axis = axis
        self.unit, self.margin_mm, _ = AXIS_WATCH[axis]
        self.residual_mm: deque[float] = deque(maxlen=WINDOW_N)
        self.bounded: deque[bool] = deque(maxlen=WINDOW_N)
        self.steps_n = 0
        self.warnings_n = 0
        self.state = "warming_up"

    @property
    def threshold_mm(self) -> float:
        return RESIDUAL_FACTOR * self.floor_mm + self.margin_mm

    def record(self, residual_mm: float, bounded: bool) -> None:
        self.residual_mm.append(abs(residual_mm))
        self.bounded.append(bounded)
        self.steps_n += 1
        self._judge()

    def figures(self) -> tuple[float, float]:
        if not self.residual_mm:
            return 0.0, 0.0
        return float(np.mean(self.residual_mm)), float(np.mean(self.bounded))

    def _judge(self) -> None:
        if len(self.residual_mm) < MIN_STEPS_N:
            return
        mean_mm, bounded = self.figures()
        no_fit = mean_mm > self.threshold_mm or bounded >= BOUNDED_FRACTION
        new = "no_fit" if no_fit else "fits"
        if new == self.state:
            return
        u = self.unit
        if new == "no_fit":
            self.warnings_n += 1
            log.warning(
                "compensation_model_does_not_fit",
                axis=self.axis.name.lower(),
                model_id=self.model_id,
                **{
                    f"mean_residual_{u}": round(mean_mm, 4),
                    f"threshold_{u}": round(self.threshold_mm, 4),
                    f"noise_floor_{u}": round(self.floor_mm, 4),
                },
                bounded_fraction=round(bounded, 3),
                steps_n=len(self.residual_mm),
                hint=no_fit_hint(self.axis),
            )
        elif self.state == "no_fit":
            log.info(
                "compensation_model_fits_again",
                axis=self.axis.name.lower(),
                model_id=self.model_id,
                **{f"mean_residual_{u}": round(mean_mm, 4)},
            )
        self.state = new

    def status(self) -> dict[str, Any]:
        mean_mm, bounded = self.figures()
        out: dict[str, Any] = {
            "axis": self.axis.name.lower(),
            "state": self.state,
            f"mean_residual_{self.unit}": round(mean_mm, 4),
            f"threshold_{self.unit}": round(self.threshold_mm, 4),
            "bounded_fraction": round(bounded, 3),
            "steps_n": self.steps_n,
        }
        if self.state == "no_fit":
            out["hint"] = calibrate_hint(self.axis)
        return out


#: executed steps kept per axis for the next activated model (`replay`)
RECENT_N = 8
#: an executed step as `observe` saw it: (context, sent, measured displacement)
Executed = tuple[StepContext, float, float]


def replay(comp: Compensator, recent: deque[Executed]) -> None:
    """Tell a compensator about to be swapped in the axis's last executed steps, so that a
    physics model's copy of the drive knows the play's side and the carriage's phase before
    its first step (a model activated between sessions, not only after a restart)."""
    try:
        for ctx, sent_mu, measured_mu in list(recent):
            comp.observe(ctx, sent_mu, measured_mu)
    except Exception as exc:  # the model then starts from its own anchor, as after a restart
        log.warning("compensation_replay_failed", model_id=comp.model_id, error=str(exc))


class WatchedCompensator(Compensator):
    """Delegates to `inner` and records, per executed step, measured minus predicted and
    whether the correction was held at the bound (one more model inference a step, unless the
    step sent is the solver's own candidate: its prediction is kept), and the step itself in
    `recent` (shared by the axis's successive wrappers)."""

    def __init__(
        self,
        inner: Compensator,
        axis: Axis = Axis.TRANSLATION,
        recent: deque[Executed] | None = None,
    ) -> None:
        self.inner = inner
        self.recent: deque[Executed] = deque(maxlen=RECENT_N) if recent is None else recent
        self.model_id = inner.model_id
        floor = noise_floor_mm(inner, AXIS_WATCH[axis][2])
        self.watch = CompensationWatch(inner.model_id, floor, axis)
        self._pending: tuple[float, bool] | None = None

    def _predicted(self, ctx: StepContext, sent_mm: float) -> float:
        predictor = getattr(self.inner, "predictor", None)
        if predictor is None or not sent_mm:
            return sent_mm  # no model: the robot is expected to do what it is told
        known = getattr(self.inner, "prediction_of", None)
        made = known(ctx, sent_mm) if known is not None else None
        if made is not None:  # the solver's own candidate: its prediction is already made
            return made
        try:
            return float(predictor.predict_one(ctx, sent_mm))
        except Exception:  # the watch must never break a step
            return sent_mm

    def compensate(self, ctx: StepContext) -> float:
        sent = self.inner.compensate(ctx)
        bound = getattr(self.inner, "max_correction_mm", None)
        bounded = (
            bound is not None
            and ctx.cmd_delta_mu != 0.0
            and abs(sent - ctx.cmd_delta_mu) >= bound - 1e-9
        )
        self._pending = (self._predicted(ctx, sent), bounded)
        return sent

    def observe(self, ctx: StepContext, sent_mu: float, measured_delta_mu: float) -> None:
        self.inner.observe(ctx, sent_mu, measured_delta_mu)
        self.recent.append((ctx, sent_mu, measured_delta_mu))
        if self._pending is not None and sent_mu:
            predicted, bounded = self._pending
            self.watch.record(measured_delta_mu - predicted, bounded)
        self._pending = None

    def reset(self) -> None:
        self._pending = None
        self.inner.reset()
