"""The plant library: effect definitions, composition, file format, simulators, generator."""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import Callable

import numpy as np
import pytest
from pydantic import ValidationError

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive.sim import SimDrive
from firmware_shims.world.plant import (
    PlantSpec,
    RunLayout,
    baseline_plant,
    default_plant,
    deterministic_response,
    load_plant,
    make_effect,
    reference_robot_path,
    simulate_runs,
)
from firmware_shims.world.plant.generate import generate_motion, generate_steplog
from protocol.messages import Axis
from protocol.steplog import read_steplog, write_steplog

U = np.array([1.0, 2.0, 4.0, 6.0, -3.0, -0.5, 8.0])
V = np.array([5.0, 10.0, 20.0, 40.0, -30.0, -5.0, 60.0])


def one_run(effects: list, u: np.ndarray = U, v: np.ndarray = V, start: float = 50.0):
    layout = RunLayout.from_runs(np.zeros(u.size, dtype=int))
    return deterministic_response(u, v, np.array([start]), effects, layout)


@pytest.mark.parametrize(
    ("effect", "expected"),
    [
        (make_effect("scale", ratio=0.05), 1.05 * U),
        (make_effect("stiction", loss_mm=0.7), np.sign(U) * np.maximum(0, np.abs(U) - 0.7)),
        (
            make_effect("step_saturation", knee_mm=3.0, slope=0.25),
            np.sign(U) * (np.abs(U) - 0.25 * np.maximum(0, np.abs(U) - 3.0)),
        ),
        (
            make_effect("velocity_lag", knee_mm_s=16.0, slope_s=0.05),
            np.sign(U) * np.maximum(0, np.abs(U) - 0.05 * np.maximum(0, np.abs(V) - 16.0)),
        ),
    ],
)
def test_per_step_effects_follow_the_table(effect, expected) -> None:
    np.testing.assert_allclose(one_run([effect]), expected, atol=1e-12)


def test_backlash_loses_the_gap_on_reversal_only() -> None:
    u = np.array([2.0, 2.0, -1.0, -1.0, 3.0, 0.1])
    det = one_run([make_effect("backlash", gap_mm=0.4)], u, np.sign(u) * 10)
    # engaged in the first direction: forward steps move fully; each reversal loses the gap
    np.testing.assert_allclose(det, [2.0, 2.0, -0.6, -1.0, 2.6, 0.1], atol=1e-12)
    # a run that starts backwards is engaged backwards
    det = one_run([make_effect("backlash", gap_mm=0.4)], -u, -np.sign(u) * 10)
    np.testing.assert_allclose(det, [-2.0, -2.0, 0.6, 1.0, -2.6, -0.1], atol=1e-12)


def test_periodic_is_a_difference_of_s_and_canonical() -> None:
    p = make_effect("periodic", amplitude_mm=-0.1, period_mm=8.0, phase_rad=7.0)
    assert p.amplitude_mm == pytest.approx(0.1)
    assert 0 <= p.phase_rad < 2 * math.pi
    assert p.phase_rad == pytest.approx((7.0 + math.pi) % (2 * math.pi))
    x = 50.0 + np.concatenate([[0.0], np.cumsum(U)])
    s = x + p.amplitude_mm * np.sin(2 * np.pi * x / 8.0 + p.phase_rad)
    np.testing.assert_allclose(one_run([p]), np.diff(s), atol=1e-12)


def test_composition_order_per_step_then_backlash_then_periodic() -> None:
    effects = [
        make_effect("periodic", amplitude_mm=0.2, period_mm=10, phase_rad=1.0),
        make_effect("backlash", gap_mm=0.5),
        make_effect("stiction", loss_mm=0.3),
    ]
    spec = PlantSpec(effects=effects)
    assert [e.name for e in spec.effects] == ["stiction", "backlash", "periodic"]
    u = np.array([2.0, -1.0, 3.0])
    y = 50.0 + np.cumsum(np.sign(u) * np.maximum(0, np.abs(u) - 0.3))  # per-step first
    z = [49.75]  # engaged forward: the play's output sits gap/2 behind
    for yi in y:
        z.append(min(max(z[-1], yi - 0.25), yi + 0.25))
    z = np.array(z)
    s = z + 0.2 * np.sin(2 * np.pi * z / 10 + 1.0)
    np.testing.assert_allclose(one_run(spec.effects, u, u * 10), np.diff(s), atol=1e-12)


def all_effects_spec(sigma: float = 0.0) -> PlantSpec:
    return PlantSpec(
        sigma_mm=sigma,
        effects=[
            make_effect("scale", ratio=0.03),
            make_effect("stiction", loss_mm=0.1),
            make_effect("step_saturation", knee_mm=3, slope=0.3),
            make_effect("velocity_lag", knee_mm_s=20, slope_s=0.02),
            make_effect("backlash", gap_mm=0.4),
            make_effect("periodic", amplitude_mm=0.1, period_mm=8, phase_rad=2.0),
        ],
    )


def test_noise_sigma_heavy_tails_and_ar1() -> None:
    rng = np.random.default_rng(0)
    n_runs, steps = 400, 50
    run = np.repeat(np.arange(n_runs), steps)
    layout = RunLayout.from_runs(run)
    u = np.full(run.size, 2.0)
    start = np.zeros(n_runs)
    e = simulate_runs(baseline_plant(0.05), u, u * 5, start, layout, rng) - u
    assert np.std(e) == pytest.approx(0.05, rel=0.03)
    spec = PlantSpec(sigma_mm=0.05, effects=[make_effect("ar1", phi=0.6)])
    e = simulate_runs(spec, u, u * 5, start, layout, rng) - u
    ok = layout.prev >= 0
    assert np.corrcoef(e[ok], e[layout.prev[ok]])[0, 1] == pytest.approx(0.6, abs=0.03)
    t = PlantSpec(sigma_mm=0.05, noise_df=3.0)
    e = simulate_runs(t, u, u * 5, start, layout, rng) - u
    from scipy import stats

    assert stats.kurtosis(e) > 3.0  # a Gaussian has 0


def test_plant_file_round_trip_and_validation(tmp_path) -> None:
    spec = all_effects_spec(0.01).model_copy(update={"noise_df": 5.0})
    spec.dump(tmp_path / "p.json")
    back = load_plant(tmp_path / "p.json")
    assert back == spec
    raw = json.loads((tmp_path / "p.json").read_text())
    raw["effects"].append({"name": "friction", "mu": 1.0})
    with pytest.raises(ValidationError):
        PlantSpec.model_validate(raw)
    with pytest.raises(ValidationError):
        PlantSpec.model_validate({"sigma_mm": 0.1, "colour": "red"})
    with pytest.raises(ValidationError):
        make_effect("stiction", loss_mm=-0.1)
    with pytest.raises(ValidationError):  # one of each effect
        PlantSpec(effects=[make_effect("scale", ratio=0.1), make_effect("scale", ratio=0.2)])
    with pytest.raises(ValueError):
        load_plant(tmp_path / "missing.json")


def test_external_rewrite_of_command_keeps_plant_consistent() -> None:
    """SimDrive rewrites command/position after an interrupted move; the next step follows."""
    spec = PlantSpec(effects=[make_effect("backlash", gap_mm=0.4)])
    sim = spec.simulator(0)
    sim.reset(10.0)
    sim.step(2.0, 10.0)
    d = sim.step(2.0, 10.0)
    # the drive stopped half-way through the second step
    sim.command_mm -= 1.0
    sim.position_mm -= 0.5 * d
    assert sim.step(1.0, 10.0) == pytest.approx(1.0)  # still engaged forward
    assert sim.step(-1.0, -10.0) == pytest.approx(-0.6)  # reversal loses the gap


def test_sim_drive_moves_through_the_plant_and_stops() -> None:
    async def main() -> tuple[float, float]:
        plant = PlantSpec(effects=[make_effect("stiction", loss_mm=0.25)])
        drive = SimDrive(Axis.TRANSLATION, plant, clock=ScaledClock(1000.0), start_mu=5.0)
        res = await drive.move_absolute(7.0, 20.0)
        return res.position_mu, drive.sim.command_mm

    pos, cmd = asyncio.run(main())
    assert pos == pytest.approx(6.75)
    assert cmd == pytest.approx(7.0)


def test_default_plant_is_the_reference_robot() -> None:
    ref = load_plant(reference_robot_path())
    assert default_plant() == ref
    names = {e.name for e in ref.effects}
    assert {"step_saturation", "velocity_lag"} <= names
    assert ref.sigma_mm <= 0.01  # irreducible noise small enough for a 0.04 mm compensator
    # the paper's in-RCS regime (3–5 mm steps) falls short deterministically
    det = one_run(ref.effects, np.array([3.0, 4.0, 5.0]), np.array([15.0, 20.0, 25.0]))
    assert det[0] == pytest.approx(3.0)
    assert 5.0 - det[2] > 0.2


def test_generator_independent_steps_speeds_retractions(tmp_path) -> None:
    cols = generate_steplog(all_effects_spec(0.05), 50, 40, seed=1)
    write_steplog(tmp_path / "g.csv", cols)
    back = read_steplog(tmp_path / "g.csv")
    np.testing.assert_allclose(back["slave_after_mm"], cols["slave_after_mm"], atol=1e-8)
    u, v = back["sent_mm"], back["master_v_mm_s"]
    assert abs(np.corrcoef(np.abs(u), np.abs(v))[0, 1]) < 0.1
    assert np.all(np.sign(u) == np.sign(v))
    s = np.sign(u).reshape(50, 40)
    assert (s[:, 1:] != s[:, :-1]).mean() > 0.05  # retractions
    assert back["slave_after_mm"].min() > -1 and back["slave_after_mm"].max() < 121
    # slave_before of a step is slave_after of the previous one
    a, b = back["slave_after_mm"].reshape(50, 40), back["slave_before_mm"].reshape(50, 40)
    np.testing.assert_allclose(a[:, :-1], b[:, 1:])
    assert np.all(np.diff(back["t_s"].reshape(50, 40), axis=1) > 0)


# -- depth friction, drift, step grid, carry-over, spread ------------------------------------------


def test_depth_friction_grows_with_the_commanded_position() -> None:
    u = np.array([2.0, 2.0, 2.0, -1.0])
    eff = make_effect("depth_friction", entry_mm=52.0, loss_mm_per_mm=0.05)
    x = 50.0 + np.concatenate([[0.0], np.cumsum(u)[:-1]])  # commanded position before each step
    loss = 0.05 * np.maximum(0.0, x - 52.0)
    np.testing.assert_allclose(
        one_run([eff], u, u * 10), np.sign(u) * np.maximum(0, np.abs(u) - loss), atol=1e-12
    )


def test_drift_scale_grows_with_session_travel_across_runs() -> None:
    u = np.array([2.0, -3.0, 1.0, 4.0])
    layout = RunLayout.from_runs(np.array([0, 0, 1, 1]))
    eff = make_effect("drift", ratio_per_m=2.0)  # the ratio grows by 2 per metre travelled
    det = deterministic_response(u, u * 10, np.array([10.0, 80.0]), [eff], layout)
    travel = np.array([0.0, 2.0, 5.0, 6.0])  # the log is one session: run 1 continues
    np.testing.assert_allclose(det, (1 + 2.0e-3 * travel) * u, atol=1e-12)


def test_quantisation_rounds_the_commanded_position_to_the_grid() -> None:
    q = make_effect("quantisation", step_mm=0.5, phase_mm=1.1)
    assert q.phase_mm == pytest.approx(0.1)  # folded into [0, step)
    u = np.array([0.3, 0.3, 0.3, -1.2])
    y = 50.0 + np.concatenate([[0.0], np.cumsum(u)])
    grid = 0.1 + 0.5 * np.round((y - 0.1) / 0.5)
    np.testing.assert_allclose(one_run([q], u, u * 10), np.diff(grid), atol=1e-12)


def test_carry_over_moves_part_of_a_step_into_the_next() -> None:
    u = np.array([2.0, 0.0, 4.0, -1.0])
    det = one_run([make_effect("carry_over", fraction=0.25)], u, u * 10)
    # the pending quarter waits over a zero step and lands with the next move
    np.testing.assert_allclose(det, [1.5, 0.0, 3.5, 0.25], atol=1e-12)


def test_spread_noise_grows_with_step_and_speed() -> None:
    spec = PlantSpec(sigma_mm=0.01, effects=[make_effect("spread", step_ratio=0.01, speed_s=0.001)])
    rng = np.random.default_rng(1)
    n = 40_000
    layout = RunLayout.from_runs(np.zeros(n, dtype=int))
    for step, speed in ((1.0, 5.0), (6.0, 40.0)):
        u = np.full(n, step)
        e = simulate_runs(spec, u, u * 0 + speed, np.zeros(1), layout, rng) - u
        assert np.std(e) == pytest.approx(0.01 + 0.01 * step + 0.001 * speed, rel=0.03)


def new_effects_spec(sigma: float = 0.0) -> PlantSpec:
    return PlantSpec(
        sigma_mm=sigma,
        effects=[
            make_effect("scale", ratio=0.02),
            make_effect("drift", ratio_per_m=0.5),
            make_effect("stiction", loss_mm=0.05),
            make_effect("depth_friction", entry_mm=30.0, loss_mm_per_mm=0.002),
            make_effect("step_saturation", knee_mm=3, slope=0.2),
            make_effect("velocity_lag", knee_mm_s=20, slope_s=0.01),
            make_effect("quantisation", step_mm=0.05, phase_mm=0.01),
            make_effect("backlash", gap_mm=0.3),
            make_effect("periodic", amplitude_mm=0.1, period_mm=8, phase_rad=2.0),
            make_effect("carry_over", fraction=0.2),
        ],
    )


@pytest.mark.parametrize("n_runs", [30, 1])  # numpy-over-runs and plain-Python play loops
@pytest.mark.parametrize(("make_spec", "seed"), [(all_effects_spec, 3), (new_effects_spec, 4)])
def test_stateful_and_vectorised_simulators_agree(
    n_runs: int, make_spec: Callable[[], PlantSpec], seed: int
) -> None:
    """The stateful simulator, reset per run (nothing carried but the travel), plays each run as
    the vectorised response does: with the classic effects and with every effect."""
    spec = make_spec()
    m = generate_motion(n_runs, 40 if n_runs > 1 else 600, np.random.default_rng(seed))
    layout = RunLayout.from_runs(m["run"])
    det = deterministic_response(m["u_mm"], m["v_mm_s"], m["start_mm"], spec.effects, layout)
    sim = spec.simulator(0)
    out = []
    for r in range(layout.n_runs):
        sim.reset(float(m["start_mm"][r]))
        a = layout.first[r]
        for i in range(a, a + layout.length[r]):
            out.append(sim.step(float(m["u_mm"][i]), float(m["v_mm_s"][i])))
        assert sim.command_mm == pytest.approx(m["start_mm"][r] + m["u_mm"][a : i + 1].sum())
        assert sim.position_mm == pytest.approx(m["start_mm"][r] + sum(out[a : i + 1]))
    np.testing.assert_allclose(out, det, atol=1e-9)


def test_consecutive_runs_carry_the_play_and_pending_motion() -> None:
    """Without a reset between runs (loopback's drive) the simulator carries every state; the
    vectorised response with `carried` runs does the same."""
    spec = new_effects_spec()
    m = generate_motion(1, 300, np.random.default_rng(5))
    run = np.repeat(np.arange(6), 50)
    layout = RunLayout.from_runs(run)
    carried = np.arange(6) > 0
    starts = np.full(6, np.nan)
    starts[0] = m["start_mm"][0]  # a carried run's start is not used
    det = deterministic_response(m["u_mm"], m["v_mm_s"], starts, spec.effects, layout, carried)
    sim = spec.simulator(0)
    sim.reset(float(m["start_mm"][0]))
    out = [sim.step(float(a), float(b)) for a, b in zip(m["u_mm"], m["v_mm_s"], strict=True)]
    np.testing.assert_allclose(out, det, atol=1e-9)
    # a run that reverses right after a consecutive one loses the play; with a reset it does not
    cols = generate_steplog(
        PlantSpec(effects=[make_effect("backlash", gap_mm=0.3)]), 20, 30, seed=3, consecutive=True
    )
    first = cols["step"] == 0
    d = cols["slave_after_mm"] - cols["slave_before_mm"]
    s = np.sign(cols["sent_mm"])
    prev_dir = np.roll(s, 1)
    rev = first & (s != prev_dir) & (cols["run"] > 0)
    assert rev.any()
    np.testing.assert_allclose(np.abs(d[rev] - cols["sent_mm"][rev]), 0.3, atol=1e-9)
    np.testing.assert_allclose(
        cols["slave_before_mm"][1:][first[1:]], cols["slave_after_mm"][:-1][first[1:]]
    )


def test_new_effects_in_a_plant_file_round_trip(tmp_path) -> None:
    spec = new_effects_spec(0.01).model_copy(
        update={
            "effects": [
                *new_effects_spec().effects,
                make_effect("ar1", phi=0.3),
                make_effect("spread", step_ratio=0.002, speed_s=0.0001),
            ]
        }
    )
    spec.dump(tmp_path / "p.json")
    assert load_plant(tmp_path / "p.json") == spec
    with pytest.raises(ValidationError):
        make_effect("carry_over", fraction=1.5)
    with pytest.raises(ValidationError):
        make_effect("quantisation", step_mm=0.0)


def test_other_initial_play_states_differ_only_until_the_play_engages() -> None:
    """`deterministic_responses` recomputes only the first steps for other initial states; the
    result equals a full play-operator run from that state."""
    from firmware_shims.world.plant import deterministic_responses
    from firmware_shims.world.plant.vector import first_direction, play_operator

    spec = new_effects_spec()
    m = generate_motion(20, 30, np.random.default_rng(8))
    layout = RunLayout.from_runs(m["run"])
    m["u_mm"][::7] *= 0.05  # small first moves that do not take up the play at once
    dets = deterministic_responses(
        m["u_mm"], m["v_mm_s"], m["start_mm"], spec.effects, layout, None, (0.0, 0.5, 1.0)
    )
    assert not np.allclose(dets[0], dets[2])
    # reference: the plant's per-step effects, backlash and periodic, by a full play run
    effs = [e for e in spec.effects if e.name not in ("carry_over", "quantisation")]
    got = deterministic_responses(
        m["u_mm"], m["v_mm_s"], m["start_mm"], effs, layout, None, (0.0, 1.0)
    )[1]
    no_play = [e for e in effs if e.name not in ("backlash", "periodic")]
    du = deterministic_response(m["u_mm"], m["v_mm_s"], m["start_mm"], no_play, layout)
    y = m["start_mm"][layout.run_of] + layout.cumsum(du)
    z0 = m["start_mm"] + first_direction(m["u_mm"], layout) * 0.15  # lost 1: the far side
    z = play_operator(y, z0, 0.3, layout)
    zb = layout.before(z, z0)
    p = spec.effect("periodic")
    w = 2 * np.pi / p.period_mm
    ref = z - zb + p.amplitude_mm * (np.sin(w * z + p.phase_rad) - np.sin(w * zb + p.phase_rad))
    np.testing.assert_allclose(got, np.where(m["u_mm"] != 0, ref, 0.0), atol=1e-9)


def test_sim_drive_simulates_the_new_effects_through_the_plant_simulator() -> None:
    """SimDrive (and the AZD-KD simulator) step a `PlantSimulator`: the drive's moves follow the
    same physics as the vectorised plant, state carried from move to move."""
    spec = PlantSpec(
        effects=[
            make_effect("quantisation", step_mm=0.25, phase_mm=0.0),
            make_effect("depth_friction", entry_mm=10.0, loss_mm_per_mm=0.01),
            make_effect("drift", ratio_per_m=8.0),
            make_effect("carry_over", fraction=0.2),
        ]
    )
    targets = [10.6, 12.1, 11.3, 14.0, 15.2]

    async def main() -> list[float]:
        drive = SimDrive(Axis.TRANSLATION, spec, clock=ScaledClock(1000.0), start_mu=10.0)
        out = []
        for t in targets:
            out.append((await drive.move_absolute(t, 20.0)).position_mu)
        return out

    pos = asyncio.run(main())
    u = np.diff(np.concatenate([[10.0], targets]))
    det = deterministic_response(
        u,
        np.sign(u) * 20.0,
        np.array([10.0]),
        spec.effects,
        RunLayout.from_runs(np.zeros(u.size, dtype=int)),
    )
    np.testing.assert_allclose(pos, 10.0 + np.cumsum(det), atol=1e-9)
    assert not np.allclose(det, u)
