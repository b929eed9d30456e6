"""The operator model: seeded, the paper's habits (faster over short distances, pauses, small
reversals), clutch re-grips when the handle runs out, and the no-hardware motion source."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ManualClock, drain

from firmware_shims.motion.config import OperatorMotionConfig, OperatorParams
from firmware_shims.motion.sim import OperatorMotionSource
from firmware_shims.registry import MOTION
from firmware_shims.world.operator_model import build_script


def _knob(script, dt: float = 0.005):
    t = np.arange(0.0, script.duration_s, dt)
    return t, np.array([script.knob.position_at(x) for x in t])


def test_seeded_and_reproducible() -> None:
    a, b = build_script(OperatorParams(seed=3)), build_script(OperatorParams(seed=3))
    c = build_script(OperatorParams(seed=4))
    assert a.knob.positions_mm == b.knob.positions_mm and a.duration_s == b.duration_s
    assert a.knob.positions_mm != c.knob.positions_mm


def test_novice_is_faster_over_short_distances() -> None:
    speeds = {30.0: [], 120.0: []}
    for seed in range(6):
        s = build_script(
            OperatorParams(seed=seed, targets_mm=[30.0, 120.0], retract=True, reversal_prob=0.0)
        )
        for t0, t1, target in s.trials:
            speeds[target].append(target / (t1 - t0))
    assert np.mean(speeds[30.0]) > 1.3 * np.mean(speeds[120.0])


def test_pauses_and_small_reversals() -> None:
    s = build_script(OperatorParams(seed=1, targets_mm=[100.0], retract=False, reversal_prob=1.0))
    t, x = _knob(s)
    v = np.diff(x) / np.diff(t)
    t0, t1, _ = s.trials[0]
    inside = (t[1:] > t0) & (t[1:] < t1)
    assert np.mean(np.abs(v[inside]) < 1e-6) > 0.05  # the hand rests between sub-movements
    back = -np.sum(np.minimum(np.diff(x)[inside], 0.0))
    assert 0.3 <= back < 0.15 * 100.0  # it steps back, but only a little
    assert np.any(v[inside] < -0.1)


def test_clutch_regrip_keeps_the_knob_on_the_handle() -> None:
    p = OperatorParams(seed=2, targets_mm=[300.0], retract=False)
    s = build_script(p)
    _, x = _knob(s)
    assert x.min() >= p.margin_mm - 1e-9 and x.max() <= p.stroke_mm - p.margin_mm + 1e-9
    assert len(s.clutch) >= 4 and s.effective_travel_mm == pytest.approx(300.0)
    # the knob travelled far more than the effective distance: the returns went unsent
    assert np.sum(np.abs(np.diff(x))) > 300.0 + 150.0


def test_motion_source_applies_the_clutch() -> None:
    clock = ManualClock(100.0)
    src = MOTION.build(
        OperatorMotionConfig(backend="operator", seed=5, targets_mm=[200.0], retract=False), clock
    )
    assert isinstance(src, OperatorMotionSource)

    samples = drain(src, clock)
    x = np.array([s.translation_mm for s in samples])
    assert x[-1] - x[0] == pytest.approx(200.0, abs=1e-6)
    assert np.max(np.abs(np.diff(x))) < 0.5
    assert any(s.clutch_engaged for s in samples)


def test_clamp_schedule() -> None:
    s = build_script(OperatorParams(targets_mm=[30.0], clamp_open_s=[(1.0, 2.0)]))
    assert s.clamp_at(0.5) and not s.clamp_at(1.5) and s.clamp_at(2.5)
