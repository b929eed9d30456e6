"""The compensators' fast paths send the same steps as before: to 1e-9 mm where they predict
the same way, to a tenth of the drive's step where the combined compensator's inversion takes
fewer runs of its learned model.

A recorded sequence of a few hundred steps (varying sizes and speeds, both directions, pauses,
new sessions, moves the compensator did not see) is replayed step by step — each step's
context, then the recorded sent step and measured displacement observed — through:

* the plant-only inversion (`model`) of a plant with every library effect, and the oracle of a
  simulated world (the noise-free world simulator): against the sent steps saved in
  `data/compensation_replay.json`, recorded with the code as it was before the fast paths
  (the plant's prediction is float64 numpy, the same on any machine to far below 1e-9 mm);
* all three, the combined compensator (the reference plant plus the shipped model as its
  learned residual, also against its saved steps) and the shipped model alone (kind
  `inverse`, on the combined's steps): against the same compensator predicting through its
  batched path only (1-element arrays; onnxruntime's dynamic-batch session, the secant).

With a learned model the inversion takes fewer of its runs (the plant inverted exactly, the
learned share by chords: `PredictiveCompensator._solve_learned`). The secant stops anywhere
within `tol_mm` (1e-4 mm) of the wanted displacement and so does the new solver, so the two
send steps up to ~2e-4 mm apart: bounded here by a tenth of the drive's 0.006 mm step.

Regenerate the saved file (only after a deliberate change of behaviour) with
`python tests/test_compensation_replay.py`.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_shims.world.plant import PlantSpec, default_plant
from protocol.messages import Axis
from slave_daemon.compensation import StepContext
from slave_daemon.compensation.compensators import (
    OnnxPredictor,
    PhysicsPredictor,
    PredictiveCompensator,
    Predictor,
)
from slave_daemon.compensation.onnx import DEFAULT_MODEL
from slave_daemon.compensation.watch import WatchedCompensator

DATA = Path(__file__).with_name("data") / "compensation_replay.json"
TOL_MM = 1e-9
#: the combined compensator against the secant's steps: a tenth of the drive's step
DRIVE_STEP_TENTH_MM = 0.1 * 0.006
STEPS_N = 300
#: every library effect (the predictor follows ar1 too)
ALL_EFFECTS = PlantSpec.model_validate(
    {
        "sigma_mm": 0.005,
        "effects": [
            {"name": "quantisation", "step_mm": 0.006, "phase_mm": 0.002},
            {"name": "scale", "ratio": -0.03},
            {"name": "drift", "ratio_per_m": -0.1},
            {"name": "stiction", "loss_mm": 0.1},
            {"name": "depth_friction", "entry_mm": 15.0, "loss_mm_per_mm": 0.0008},
            {"name": "step_saturation", "knee_mm": 2.0, "slope": 0.1},
            {"name": "velocity_lag", "knee_mm_s": 8.0, "slope_s": 0.01},
            {"name": "backlash", "gap_mm": 0.2},
            {"name": "periodic", "amplitude_mm": 0.03, "period_mm": 6.0, "phase_rad": 0.4},
            {"name": "carry_over", "fraction": 0.1},
            {"name": "ar1", "phi": 0.3},
        ],
    }
)
#: a simulated world: library effects plus every deterministic world-only kind
WORLD = PlantSpec.model_validate(
    {
        "sigma_mm": 0.005,
        "effects": [
            {"name": "stiction", "loss_mm": 0.05},
            {"name": "backlash", "gap_mm": 0.1},
            {"name": "periodic", "amplitude_mm": 0.03, "period_mm": 6.0},
        ],
        "world": [
            {"kind": "speed_limit", "max_mm_s": 20.0, "dwell_s": 0.05},
            {"kind": "direction_lead", "forward_ratio": -0.02, "backward_ratio": 0.015},
            {"kind": "warmup_drift", "ratio": -0.01, "length_m": 0.5},
            {"kind": "accel_slip", "knee_mm_s2": 50.0, "loss_mm_per_mm_s2": 0.0005},
            {"kind": "dahl_hysteresis", "width_mm": 0.08, "length_mm": 0.5},
        ],
    }
)
PLANTS = {"all-effects": ALL_EFFECTS, "world": WORLD}


def compensator(case: str) -> PredictiveCompensator:
    predictor: Predictor
    if case == "combined":
        predictor = PhysicsPredictor(default_plant(), residual=OnnxPredictor(DEFAULT_MODEL))
    elif case == "learned":  # the shipped model alone (kind inverse), on the combined's steps
        predictor = OnnxPredictor(DEFAULT_MODEL)
    else:
        predictor = PhysicsPredictor(PLANTS[case])
    return PredictiveCompensator(predictor, rule="inverse", feedback=True, max_correction_mm=1.0)


def robot(case: str) -> Any:
    return (default_plant() if case == "combined" else PLANTS[case]).simulator(11)


def commands(seed: int = 3) -> list[tuple[float, float, str]]:
    """(commanded step mm, signed master speed mm/s, event) per step: runs of 5–40 steps of
    0.02–10 mm at 1–30 mm/s, each way, with pauses; an event ("session", "unseen") before
    some runs."""
    rng = np.random.default_rng(seed)
    out: list[tuple[float, float, str]] = []
    sign = 1.0
    while len(out) < STEPS_N:
        event = str(rng.choice(["", "", "session", "unseen"]))
        for k in range(int(rng.integers(5, 40))):
            sizes = [rng.uniform(0.02, 0.5), rng.uniform(1, 5), rng.uniform(1, 10)]
            size = float(rng.choice(sizes))
            v = sign * float(rng.uniform(1, 30))
            cmd = 0.0 if rng.random() < 0.05 else sign * size
            out.append((cmd, v, event if k == 0 else ""))
        sign = -sign
    return out[:STEPS_N]


def record(case: str) -> list[list[float]]:
    """The closed loop on the noisy robot: per step the context's fields, the sent step, the
    measured displacement and whether a new session started."""
    comp, sim = compensator(case), robot(case)
    sim.reset(60.0)
    master = drive = 60.0
    rows = []
    for cmd, v, event in commands():
        if event == "unseen":  # a jog: the drive moves without the compensator
            sim.step(0.7, 5.0)
            drive += 0.7
        if event:
            comp.reset()
            master = sim.position_mm
        ctx = StepContext(Axis.TRANSLATION, cmd, master + cmd, v, sim.position_mm, drive, 2.0)
        sent = comp.compensate(ctx)
        d = sim.step(sent, math.copysign(abs(v), sent) if sent else 0.0)
        comp.observe(ctx, sent, d)
        pos = ctx.slave_position_mu
        rows.append([cmd, master + cmd, v, pos, drive, sent, d, float(bool(event))])
        master += cmd
        drive += sent
    return rows


class BatchedPath(Predictor):
    """A predictor seen only through `predict` (candidate arrays): the path before the scalar
    fast paths."""

    def __init__(self, inner: Predictor) -> None:
        self.inner = inner

    def predict(self, ctx: StepContext, u_mm: np.ndarray) -> np.ndarray:
        return self.inner.predict(ctx, u_mm)

    def applies(self, ctx: StepContext, u_mm: float) -> bool:
        return self.inner.applies(ctx, u_mm)

    def observe(self, ctx: StepContext, sent_mm: float, measured_mm: float) -> None:
        self.inner.observe(ctx, sent_mm, measured_mm)

    def reset(self) -> None:
        self.inner.reset()


def replay(comp: PredictiveCompensator, rows: list[list[float]]) -> tuple[np.ndarray, int]:
    """The sent step of each recorded context, and how many steps needed the bracketing."""
    bracketed = [0]
    inner = comp._bracket

    def counting(*args: Any) -> Any:
        bracketed[0] += 1
        return inner(*args)

    comp._bracket = counting  # type: ignore[method-assign]
    sent = []
    for cmd, target, v, pos, drive, was_sent, d, new_session in rows:
        if new_session:
            comp.reset()
        ctx = StepContext(Axis.TRANSLATION, cmd, target, v, pos, drive, 2.0)
        sent.append(comp.compensate(ctx))
        comp.observe(ctx, was_sent, d)
    return np.array(sent), bracketed[0]


@pytest.fixture(scope="module")
def saved() -> dict[str, list[list[float]]]:
    return json.loads(DATA.read_text(encoding="utf-8"))


def tolerance(case: str) -> float:
    return DRIVE_STEP_TENTH_MM if case in ("combined", "learned") else TOL_MM


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", [*sorted(PLANTS), "combined"])
def test_the_inversion_sends_what_it_sent_before(saved, case: str) -> None:
    rows = saved[case]
    assert len(rows) == STEPS_N
    got, bracketed = replay(compensator(case), rows)
    want = np.array([r[5] for r in rows])
    assert np.max(np.abs(got - want)) <= tolerance(case)
    if case != "combined":
        assert bracketed >= 5  # the bracketing search is part of what was replayed


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", [*sorted(PLANTS), "combined", "learned"])
def test_the_fast_path_sends_what_the_batched_path_sends(saved, case: str) -> None:
    rows = saved["combined" if case == "learned" else case]
    fast, _ = replay(compensator(case), rows)
    ref = compensator(case)
    ref.predictor = BatchedPath(ref.predictor)
    batched, bracketed = replay(ref, rows)
    assert np.max(np.abs(fast - batched)) <= tolerance(case)
    assert np.count_nonzero(fast != np.array([r[0] for r in rows])) > STEPS_N // 2
    if case not in ("combined", "learned"):
        assert bracketed >= 5


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", [*sorted(PLANTS), "combined"])
def test_the_watch_records_the_prediction_of_the_step_sent(saved, case: str) -> None:
    """The compensation watch takes the solver's own prediction of the sent step when it has
    one: the same number as predicting that step afresh, one inference a step fewer. With a
    learned share a step held at the bound has it too (predicted there by the solver)."""
    comp = compensator(case)
    watched = WatchedCompensator(comp)
    kept = moves = 0
    for cmd, target, v, pos, drive, was_sent, d, new_session in saved[case]:
        if new_session:
            watched.reset()
        ctx = StepContext(Axis.TRANSLATION, cmd, target, v, pos, drive, 2.0)
        sent = watched.compensate(ctx)
        if sent:
            assert watched._pending is not None
            fresh = comp.predictor.predict_one(ctx, sent)
            assert watched._pending[0] == pytest.approx(fresh, abs=1e-12)
            kept += comp.prediction_of(ctx, sent) is not None
            moves += 1
        watched.observe(ctx, was_sent, d)
    assert kept > STEPS_N // 3  # the rest were held at the bound, or were pauses
    if case == "combined":  # the rest (23): a solution that would reverse the command
        assert kept >= 0.9 * moves


@pytest.mark.timeout(60)
def test_the_one_window_session_predicts_what_the_batched_one_does() -> None:
    """Bit for bit, on windows the slave builds (a history of steps, then each candidate)."""
    rng = np.random.default_rng(7)
    pred = OnnxPredictor(DEFAULT_MODEL)
    for _ in range(50):
        u = float(rng.uniform(-11, 11))
        ctx = StepContext(Axis.TRANSLATION, u, 0.0, float(rng.uniform(-30, 30)), 0.0, 0.0)
        candidates = u + rng.uniform(-1, 1, 4)
        batched = pred.predict(ctx, candidates)
        assert [pred.predict_one(ctx, float(c)) for c in candidates] == batched.tolist()
        # the bound input holds the last candidate's window, as the batched path builds it
        window = pred.window.window(float(candidates[-1]), ctx.master_v_mu_s)
        assert np.array_equal(pred.model.window_one, window)
        # two candidates in one run (the inversion's first): the same numbers, the same windows
        learned = pred.learned_two(ctx, float(candidates[0]), float(candidates[1]))
        assert list(learned) == (batched[:2] - candidates[:2]).tolist()
        assert np.array_equal(
            pred.model.window_two, pred.window.windows(candidates[:2], ctx.master_v_mu_s)
        )
        pred.observe(ctx, u, u * float(rng.uniform(0.8, 1.1)))


class Runs:
    """Counts a learned model's runs (one or two windows each)."""

    def __init__(self, model: Any) -> None:
        self.n = 0
        for name in ("predict_one", "predict_two"):
            setattr(model, name, self._counted(getattr(model, name)))

    def _counted(self, run: Any) -> Any:
        def counted() -> Any:
            self.n += 1
            return run()

        return counted


@pytest.mark.timeout(60)
def test_the_combined_inversion_takes_fewer_runs_to_the_same_tolerance(saved) -> None:
    """Each step the solver sends is within `tol_mm` of what it must achieve (or held at the
    bound, its prediction short of it), in fewer runs of the learned model than the secant's
    three; a step like the last takes one."""
    comp = compensator("combined")
    runs = Runs(comp.predictor.model)
    solved_n = held_n = 0
    for cmd, target, v, pos, drive, was_sent, d, new_session in saved["combined"]:
        if new_session:
            comp.reset()
        ctx = StepContext(Axis.TRANSLATION, cmd, target, v, pos, drive, 2.0)
        sent = comp.compensate(ctx)
        assert comp._solved is not None or not cmd
        if comp._solved is not None and comp._solved[0] != sent:
            assert sent == cmd  # the solution would have reversed the command: sent as it is
        elif cmd:
            desired = comp.desired_mm(ctx)
            predicted = comp._solved[1]
            if abs(sent - cmd) >= comp.max_correction_mm - 1e-12:  # held at the bound
                held_n += 1
                assert (predicted - desired) * np.sign(sent - cmd) < 0  # short of what is wanted
            else:
                solved_n += 1
                assert abs(predicted - desired) < comp.tol_mm
        comp.observe(ctx, was_sent, d)
    assert solved_n > STEPS_N // 2 and held_n > 10
    assert runs.n / (solved_n + held_n) < 2.4  # the secant: 3 or more
    steady = StepContext(Axis.TRANSLATION, 4.0, 64.0, 10.0, 60.0, drive, 2.0)
    comp.compensate(steady)
    before = runs.n
    for _ in range(5):
        comp.compensate(steady)
    assert runs.n - before == 5


if __name__ == "__main__":
    DATA.parent.mkdir(exist_ok=True)
    data = {case: record(case) for case in [*sorted(PLANTS), "combined"]}
    DATA.write_text(json.dumps(data) + "\n", encoding="utf-8")
    print(f"wrote {DATA}", file=sys.stderr)
