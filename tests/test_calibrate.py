"""`rcs calibrate`'s parts: the excitation design, the acceptance test, and the slave's
compensation watch (knowing when to calibrate). The whole loop through real processes is in
test_calibrate_e2e.py."""

from __future__ import annotations

import numpy as np
import pytest
from structlog.testing import capture_logs

from firmware_shims.world.plant import PlantSpec, default_plant
from slave_daemon.compensation import CompensationConfig
from slave_daemon.compensation.compensators import build
from slave_daemon.compensation.watch import HINT, WatchedCompensator
from tools.calibrate.design import MARGIN_MM, Director, Limits, excitation
from tools.calibrate.pipeline import paired_better
from tools.calibrate.runs import validation_strokes
from tools.inprocess import run_strokes

LIMITS = Limits(15.0, 135.0, 10.0, 50.0)
#: the robot of the issue: step saturation knee 2 mm, slope 0.2, backlash 0.15 mm
UNLIKE = PlantSpec.model_validate(
    {
        "sigma_mm": 0.0067,
        "effects": [
            {"name": "step_saturation", "knee_mm": 2.0, "slope": 0.2},
            {"name": "backlash", "gap_mm": 0.15},
        ],
    }
)


def test_design_fills_the_budget_and_spreads_over_what_the_master_can_do() -> None:
    d = excitation(2000, LIMITS, seed=3)
    assert d.n == 2000
    s = d.summary()
    assert s["size_mm_min"] < 0.05 and 9.0 < s["size_mm_max"] <= LIMITS.max_step_mm
    assert s["speed_mm_s_min"] < 2.0 and 28.0 < s["speed_mm_s_max"] <= 30.0
    assert s["reversals_n"] > 20 and s["dwells_n"] > 100
    assert s["blocks"]["probe"] == 13  # the speed probe opens it
    assert all(v > 300 for k, v in s["blocks"].items() if k != "probe")
    # the real robot's time is stated (motion, dwells and the link's per-step cost)
    assert 10 * 60 < d.real_time_s() < 60 * 60
    assert excitation(2000, LIMITS, seed=3).steps == d.steps  # seeded
    with pytest.raises(ValueError):
        excitation(0, LIMITS)


def test_director_covers_the_stroke_both_ways_within_the_limits() -> None:
    """Played on a robot that falls 20 % short, as the excitation plays it (the direction is
    decided from the measured position): never outside the limits less the margin."""
    d = excitation(1500, LIMITS, seed=1)
    pos = 15.0  # the slave's start: on the soft limit, inside the margin
    director = Director(LIMITS, pos)
    signs, positions = [], []
    for st in d.steps:
        delta, _ = director.direction(st, pos)
        assert abs(delta) <= LIMITS.max_step_mm
        end = pos + delta
        assert min(pos, LIMITS.min_mm + MARGIN_MM) - 1e-9 <= end
        assert end <= max(pos, LIMITS.max_mm - MARGIN_MM) + 1e-9
        pos += 0.8 * delta
        signs.append(np.sign(delta))
        positions.append(pos)
    assert director.run > 10  # many strokes
    assert min(positions) < 25.0 and max(positions) > 125.0  # the whole stroke
    assert 0.3 < np.mean(np.array(signs) > 0) < 0.7  # both directions


def test_validation_is_the_papers_in_rcs_experiment_both_ways() -> None:
    strokes = validation_strokes(4, seed=5, min_mm=15.0, max_mm=135.0)
    for i, st in enumerate(strokes):
        assert np.sum(st.steps_mm) == pytest.approx(118.0 if i % 2 == 0 else -118.0)
        assert all(3.0 <= abs(s) <= 5.0 for s in st.steps_mm[:-1])
        assert all(5.0 <= abs(v) <= 16.0 for v in st.v_mm_s)
        end = st.start_mm + float(np.sum(st.steps_mm))
        assert min(st.start_mm, end) == pytest.approx(16.0)
        assert max(st.start_mm, end) == pytest.approx(134.0)
    wide = validation_strokes(2, seed=5, min_mm=0.0, max_mm=200.0)
    assert np.sum(wide[0].steps_mm) == pytest.approx(120.0)  # the paper's 120 mm when it fits
    with pytest.raises(ValueError, match="no room"):
        validation_strokes(2, seed=5, min_mm=0.0, max_mm=5.0)


def test_acceptance_needs_a_gain_beyond_run_to_run_noise() -> None:
    assert paired_better([0.3, 0.31, 0.29, 0.3], [0.03, 0.04, 0.03, 0.035])["better"]
    assert not paired_better([0.3, 0.01, 0.3, 0.01], [0.02, 0.3, 0.02, 0.3])["better"]
    assert not paired_better([0.03, 0.04], [0.3, 0.31])["better"]  # worse
    assert not paired_better([0.1], [0.01])["better"]  # one run says nothing about noise


def test_acceptance_is_better_on_one_figure_and_not_worse_on_the_other() -> None:
    from tools.calibrate.pipeline import acceptable

    gain = paired_better([0.3, 0.31, 0.29, 0.3], [0.03, 0.04, 0.03, 0.035])
    even = paired_better([0.02, 0.016, 0.018, 0.02], [0.02, 0.016, 0.018, 0.02])
    loss = paired_better([0.03, 0.04, 0.03, 0.035], [0.3, 0.31, 0.29, 0.3])
    assert loss["worse"] and not even["worse"] and not gain["worse"]
    assert acceptable({"step_max": gain, "end": even})
    assert acceptable({"step_max": even, "end": gain})
    assert not acceptable({"step_max": gain, "end": loss})
    assert not acceptable({"step_max": even, "end": even})


def _watch_on(plant: PlantSpec) -> WatchedCompensator:
    from tools.evaluation.experiments import experiments

    rcs = next(e for e in experiments() if e.name == "in_rcs")
    comp = WatchedCompensator(build(CompensationConfig()))  # the shipped GRU, inverse + trim
    run_strokes(plant, lambda: comp, rcs.strokes(2, seed=0), seed=4)
    return comp


def test_watch_is_quiet_on_the_robot_the_model_fits() -> None:
    with capture_logs() as logs:
        comp = _watch_on(default_plant())
    st = comp.watch.status()
    assert st["state"] == "fits", st
    assert st["mean_residual_mm"] < st["threshold_mm"] and st["bounded_fraction"] < 0.25
    assert not [e for e in logs if e["event"] == "compensation_model_does_not_fit"]


def test_watch_says_once_that_the_model_does_not_fit_an_unlike_robot() -> None:
    with capture_logs() as logs:
        comp = _watch_on(UNLIKE)
    st = comp.watch.status()
    assert st["state"] == "no_fit", st
    assert st["mean_residual_mm"] > st["threshold_mm"]
    assert st["hint"] == "run `rcs calibrate`"
    warnings = [e for e in logs if e["event"] == "compensation_model_does_not_fit"]
    assert len(warnings) == 1 and warnings[0]["log_level"] == "warning"
    assert warnings[0]["hint"] == HINT and "rcs calibrate" in HINT


def test_the_plant_candidate_is_judged_on_runs_its_fit_never_saw(tmp_path) -> None:
    """The analysis refitted on the training runs alone finds the robot's friction growing
    along the stroke; the kind with the lower held-out mean |error| is the candidate."""
    from tools.calibrate.train import choose_kind, plant_on_runs
    from tools.training.dataset import errors, load_steplogs, oracle_predictions, split_by_run
    from tools.training.record import record

    robot = PlantSpec.model_validate(
        {
            "sigma_mm": 0.0067,
            "effects": [{"name": "depth_friction", "entry_mm": 15.0, "loss_mm_per_mm": 0.0008}],
        }
    )
    log_path = tmp_path / "steps.csv"
    record(robot, log_path, per_value_n=60, seed=2, design="wide", progress=False)
    ds = load_steplogs([log_path])
    tr, held = split_by_run(ds, 0.3, 0)
    fitted = plant_on_runs(log_path, ds.run_key[tr], seed=0)
    assert "depth_friction" in [e.name for e in fitted.effects]
    test = ds.subset(held)
    plant_err = oracle_predictions(test, fitted) - test.y
    # at the noise floor on the held-out runs, far below "the slave does what it is told"
    assert errors(plant_err + test.y, test.y)["mae_mm"] < 1.5 * 0.0067
    assert errors(test.u_mm, test.y)["mae_mm"] > 4 * 0.0067
    worse = test.u_mm - test.y
    assert choose_kind(worse, plant_err, "auto")[0] == "plant"
    assert choose_kind(plant_err * 0.5, plant_err, "auto")[0] == "gru"
    assert choose_kind(worse, plant_err, "gru")[0] == "gru"
    assert choose_kind(worse, None, "auto") == ("gru", "no extended plant")


class _FrictionMaster:
    """A scripted master's positioning against a robot whose every step loses `loss_mm`
    (friction deep in the stroke): `move_to` itself, the link replaced by the plant."""

    def __init__(self, position_mm: float, loss_mm: float) -> None:
        from tools.client import ScriptedMaster, Target

        self.master = ScriptedMaster(Target("127.0.0.1", 1))
        self.master.position_mm = position_mm
        self.loss_mm = loss_mm
        self.steps_n = 0
        self.master.step = self.step  # type: ignore[method-assign]

    async def step(self, delta_mm: float, v_mm_s: float, target_mm: float, *a, **k):
        from types import SimpleNamespace

        from protocol.messages import AckStatus

        self.steps_n += 1
        moved = np.sign(delta_mm) * max(0.0, abs(delta_mm) - self.loss_mm)
        self.master.position_mm += moved
        return SimpleNamespace(status=AckStatus.DONE)


def test_positioning_ends_where_short_steps_no_longer_move() -> None:
    """Near its goal a step that gets no nearer ends the positioning (the run starts there);
    a carriage that does not come near its goal at all is still an error, in one line."""
    import asyncio

    from tools.client import STUCK_MM, ClientError

    fm = _FrictionMaster(120.0, loss_mm=0.096)
    asyncio.run(fm.master.move_to(134.5, 10.0, 10.0, tol_mm=0.05))
    assert 0.05 < 134.5 - fm.master.position_mm < STUCK_MM and fm.steps_n < 6
    blocked = _FrictionMaster(120.0, loss_mm=20.0)
    with pytest.raises(ClientError, match=r"could not bring the carriage to 134\.500"):
        asyncio.run(blocked.master.move_to(134.5, 10.0, 10.0, tol_mm=0.05))


def test_the_director_keeps_the_slaves_commanded_position_inside_the_limits() -> None:
    """On a robot that loses motion the slave's commanded position runs ahead of the measured
    one; the slave refuses a step that takes either past a soft limit, so a step is fitted to
    whichever is nearer the limit it heads for."""
    director = Director(Limits(15.0, 135.0, 10.0, 50.0), 120.0)
    director.sign = 1.0
    hi = 135.0 - MARGIN_MM
    assert director.fit(30.0, 120.0) == pytest.approx(hi - 120.0)
    assert director.fit(30.0, 120.0, commanded_mm=122.0) == pytest.approx(hi - 122.0)
    assert director.fit(30.0, 122.0, commanded_mm=120.0) == pytest.approx(hi - 122.0)
    director.sign = -1.0
    assert director.fit(30.0, 20.0, commanded_mm=18.0) == pytest.approx(-(18.0 - 15.0 - MARGIN_MM))


def _fake_result(step_mm: float) -> dict:
    m = {
        "step_max_mm": step_mm,
        "step_median_mm": step_mm / 3,
        "end_max_mm": 0.012,
        "end_median_mm": 0.006,
        "runs_n": 4,
        "steps_n": 120,
    }
    paired = {"gain_mm": 0.0, "se_mm": 0.001, "better": False, "worse": False}
    return {
        "before": m,
        "after": m,
        "same_noise": {"before": m, "after": m, "oracle": m},
        "oracle_repeat": m,
        "oracle_hair": m,
        "floor": m,
        "versus_oracle": {"step_max": paired, "end": paired},
        "accepted": True,
        "effects": [{"name": "stiction"}],
        "training": {"variant": "v", "kind": "plant", "kind_reason": "r"},
        "stages_s": {"excitation": 1.0},
        "steps_recorded": 400,
        "model_id": "plant-x",
    }


def test_the_bench_measures_the_other_robots_when_one_fails(monkeypatch, tmp_path) -> None:
    """A robot whose calibration stops is a row with its reason (the first row here, so it
    keeps the table's columns) and counts as not met; the robots after it are measured."""
    import argparse

    import tools.calibrate.pipeline as pipeline
    from tools.bench import calibrate as bench
    from tools.client import ClientError

    def fake(plant_file, opts):
        if opts.work.name == "speed-cap":
            opts.stages_s["excitation"] = 2.0
            raise ClientError("step POSITION_MISMATCH: 5.07 mm short\nsecond line")
        if opts.work.name == "slip":
            raise KeyError("after")
        return _fake_result(0.04)

    monkeypatch.setattr(pipeline, "calibrate_loopback", fake)
    monkeypatch.setattr(pipeline, "quiet_logs", lambda: None)
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(["--robots", "speed-cap,slip,lead", "--work", str(tmp_path)])
    res = bench.run(args)
    failed = [r for r in res.rows if r["model"].startswith("failed")]
    assert [r["robot"] for r in failed] == ["speed-cap", "slip"]
    assert failed[0]["model"] == "failed in excitation: step POSITION_MISMATCH: 5.07 mm short"
    assert failed[1]["model"] == "failed in start: KeyError: 'after'"
    assert list(res.rows[0]) == list(bench.ROW_KEYS)
    assert any(r["robot"] == "lead" and r["model"] == "twin: after" for r in res.rows)
    assert res.figures["failed"] == ["slip", "speed-cap"]
    assert res.figures["robots"]["lead"]["met"] and not res.figures["all_met"]
    assert "speed-cap: FAILED in excitation" in res.table()


class _PlantMaster:
    """The slave as `record_excitation` sees it, over a simulated robot in-process: steps
    executed uncompensated, a new session starting the slave's command where the carriage is.
    `late_mm` keeps what each step left to land in the next one (a speed-capped drive)."""

    def __init__(self, robot: PlantSpec, limits: Limits) -> None:
        self.sim = robot.simulator(5)
        self.sim.reset(limits.min_mm)
        self.late_mm: list[float] = []
        self.sessions_n = 0

    async def session(self, _target: object) -> _PlantMaster:
        self.sessions_n += 1
        self.position_mm = self.commanded_mm = self.sim.position_mm
        return self

    async def step(self, delta_mm: float, v_mm_s: float, target_mm: float, *a, **k):
        from types import SimpleNamespace

        from protocol.messages import AckReason, AckStatus

        before = self.sim.position_mm
        self.sim.step(delta_mm, v_mm_s)
        self.late_mm.append(abs(getattr(self.sim, "_late", 0.0)))
        self.position_mm = self.sim.position_mm
        self.commanded_mm += delta_mm
        return SimpleNamespace(
            status=AckStatus.DONE,
            reason=AckReason.NONE,
            detail="",
            sent_delta_mu=delta_mm,
            slave_before_mu=before,
            slave_after_mu=self.sim.position_mm,
            move_ms=1.0,
            total_ms=1.0,
            force_n=None,
        )

    async def stop(self, reason: str) -> None:
        pass

    async def __aexit__(self, *exc: object) -> None:
        pass


def _record(monkeypatch, tmp_path, robot: PlantSpec, steps_n: int):
    import asyncio

    from tools.calibrate import runs

    fake = _PlantMaster(robot, LIMITS)
    monkeypatch.setattr(runs, "_excitation_session", fake.session)
    design = excitation(steps_n, LIMITS, seed=2)
    out = tmp_path / "excitation.csv"
    rec = asyncio.run(runs.record_excitation(None, design, out, time_scale=1e6))  # type: ignore[arg-type]
    return fake, design, rec


def test_the_excitation_probes_the_speed_first_and_keeps_a_capped_drive_within_its_tolerance(
    monkeypatch, tmp_path
) -> None:
    """On the speed-capped robot (12 mm/s, 50 ms to finish a step) the probe measures the cap;
    the steps that would leave more than a millimetre to land later are played slower, so no
    step ends near the drive's 5 mm tolerance (played as designed, some would pass it)."""
    from tools.bench.calibrate import robot_plant
    from tools.calibrate.design import LATE_MAX_MM, probe_block

    fake, design, rec = _record(monkeypatch, tmp_path, robot_plant("speed-cap"), 600)
    assert [s.block for s in design.steps[: len(probe_block(LIMITS))]] == ["probe"] * 13
    assert design.n == 600 and design.summary()["blocks"]["probe"] == 13
    speed = rec.speed
    assert speed["cap_mm_s"] == pytest.approx(12.0, abs=0.3), speed
    assert speed["dwell_s"] == pytest.approx(0.05, abs=0.01), speed
    assert 20 < speed["slowed_n"] < 300
    after_probe = fake.late_mm[1 + 13 :]  # the first take-up, the probe
    # the cap measured to ~1 %: about a millimetre, far from the 5 mm that faults
    assert max(fake.late_mm) > 1.5 and max(after_probe) <= 1.25 * LATE_MAX_MM
    from tools.calibrate.design import SpeedPlan

    plan = SpeedPlan(speed["cap_mm_s"], speed["dwell_s"])
    assert max(plan.late_of(s.size_mm, s.v_mm_s) for s in design.steps) > 5.0
    # a robot that follows at every speed: nothing is slowed
    _, _, plain = _record(monkeypatch, tmp_path, UNLIKE, 200)
    assert plain.speed["cap_mm_s"] is None and plain.speed["slowed_n"] == 0


def test_the_recorded_runs_keep_a_cyclic_lead_error_in_phase(monkeypatch, tmp_path) -> None:
    """On the robot that loses 0.1 mm every step, the cyclic error of its 6 mm lead acts at
    where the carriage is; the analysis takes a run's commanded position from its measured
    start, so runs of at most `SEGMENT_STEPS` steps (each after a take-up) keep that position
    within a millimetre of the carriage and the cycle stands out of the residual; chained over
    whole strokes (the runs as they were) it is smeared out."""
    from protocol.steplog import read_steplog
    from tools.analysis.data import StepData
    from tools.analysis.model import harmonic_f
    from tools.bench.calibrate import robot_plant
    from tools.calibrate.design import SEGMENT_STEPS

    fake, _, rec = _record(monkeypatch, tmp_path, robot_plant("stiction-cyclic"), 1200)
    cols = read_steplog(rec.path)
    data = StepData.from_columns(cols)
    assert not data.carried.any()  # every run re-anchored at its measured start
    assert data.layout.length[1:].max() <= SEGMENT_STEPS  # after the probe run
    assert rec.take_ups_n == data.n_runs
    assert fake.sessions_n < data.n_runs / 2  # a session a stroke, several runs a stroke
    u, v = data.u_mm, np.abs(data.v_mm_s)
    # the robot's losses (stiction, velocity lag) taken out: the cyclic error is what is left
    r = data.d_mm - (u - np.sign(u) * (0.1 + 0.01 * np.maximum(0.0, v - 8.0)))
    m = data.moving

    def f_at_6mm(xb: np.ndarray) -> float:
        return float(next(harmonic_f(xb[m] + u[m], xb[m], r[m], np.array([1 / 6.0])))[1][0])

    assert f_at_6mm(data.x_before_mm) > 100.0
    # the same steps with the position chained over each stroke (a session)
    stroke = np.cumsum(np.r_[True, np.sign(u[1:]) != np.sign(u[:-1])])
    first = np.r_[True, stroke[1:] != stroke[:-1]]
    chained = np.empty_like(u)
    for k in np.unique(stroke):
        i = np.flatnonzero(stroke == k)
        chained[i] = data.start_mm[data.layout.run_of[i[0]]] + np.r_[0.0, np.cumsum(u[i])[:-1]]
    assert first.sum() < data.n_runs and f_at_6mm(chained) < 0.2 * f_at_6mm(data.x_before_mm)


def test_the_search_for_a_cyclic_error_stays_within_what_a_plant_file_holds() -> None:
    """A fold's fit may run to the search's bound (on the excitation of the stiction-cyclic
    robot one went to amplitude 20 mm, period 0.5 mm): the bound must make a valid plant, or
    the whole analysis stops with a validation error."""
    from firmware_shims.world.plant.effects import Periodic, make_effect
    from tools.analysis.model import DataRanges

    ranges = DataRanges(0.1, 10.0, 1.0, 30.0, 15.0, 135.0, 2.0, 0.007)
    lo, hi, _ = Periodic.search(ranges)["amplitude_mm"]
    assert make_effect("periodic", amplitude_mm=hi, period_mm=0.5, phase_rad=0.0).amplitude_mm == hi
    assert make_effect("periodic", amplitude_mm=lo, period_mm=0.5, phase_rad=0.0)
