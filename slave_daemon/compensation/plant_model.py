"""The physics predictor: the plant file's deterministic response, stepped along the drive's
life.

A noise-free copy of the plant simulator (with a simulated robot's world-only physics, if its
plant file has any: then it is that world's oracle) follows every executed step, so backlash
and periodic state stay in step with the drive; candidate steps are predicted from its state
(`PlantSimulator.preview`: a grid at once, or one candidate on floats, `predict_one`, as the
inversion's iterations ask). The state is the drive's, not the session's: it carries
across master sessions (the carriage does), and is anchored afresh — the play's output and the
cyclic error's argument at the measured carriage position — whenever the drive's command is
not where this copy left it (the first step, moves it did not see, a stop part-way). With an
`ar1` effect the expected error of the next step is `phi` times the last measured one — what
an oracle that knows the plant would predict.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from firmware_shims.world.plant import PlantSpec


def plant_id(spec: PlantSpec) -> str:
    """Content id of a plant (the physics predictor's model id)."""
    digest = hashlib.sha256(spec.model_dump_json().encode()).hexdigest()
    return f"plant-{digest[:12]}"


class PlantPredictor:
    def __init__(self, spec: PlantSpec) -> None:
        self.spec = spec
        self.model_id = plant_id(spec)
        self._phi = spec.phi
        self._sim = spec.simulator(0, noise=False)
        self._started = False
        self._e_mm = 0.0

    def reset(self) -> None:
        """A new master session: the drive's physical state carries on (nothing to forget)."""

    def _sync(self, drive_command_mm: float, position_mm: float) -> None:
        if self._started and math.isclose(self._sim.command_mm, drive_command_mm, abs_tol=1e-9):
            return
        where = drive_command_mm if math.isnan(position_mm) else position_mm
        self._sim.anchor(drive_command_mm, where)
        self._started = True
        self._e_mm = 0.0

    def predict(
        self,
        drive_command_mm: float,
        u_mm: np.ndarray,
        v_mm_s: float,
        position_mm: float = math.nan,
    ) -> np.ndarray:
        """Expected displacement of each candidate step (`position_mm`: the measured carriage
        position, for anchoring; the command when unknown)."""
        self._sync(drive_command_mm, position_mm)
        u = np.asarray(u_mm, dtype=float)
        return np.where(u != 0, self._sim.preview(u, v_mm_s) + self._phi * self._e_mm, 0.0)

    def predict_one(
        self, drive_command_mm: float, u_mm: float, v_mm_s: float, position_mm: float = math.nan
    ) -> float:
        """`predict` of one candidate, on floats (the inversion's iterations)."""
        self._sync(drive_command_mm, position_mm)
        if not u_mm:
            return 0.0
        return float(self._sim.preview(float(u_mm), v_mm_s)) + self._phi * self._e_mm

    def observe(
        self,
        drive_command_mm: float,
        sent_mm: float,
        v_mm_s: float,
        measured_mm: float,
        position_mm: float = math.nan,
    ) -> None:
        self._sync(drive_command_mm, position_mm)
        v = math.copysign(abs(v_mm_s), sent_mm) if sent_mm else 0.0
        det = self._sim.step(sent_mm, v)
        self._e_mm = measured_mm - det if sent_mm else self._phi * self._e_mm
