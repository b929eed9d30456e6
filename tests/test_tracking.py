"""Tracking lag: when the hand reached each step's target (`HandTrace`), the physical limits
of `rcs bench tracking`, and the step-log columns and loopback summary written end to end by
the two daemons."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from processes import rcs_loopback

from firmware_shims.drive.azd_kd.units import Trapezoid
from protocol.tracking import HandTrace
from tools.bench.tracking import queued_limits_s, step_limits_s


def ramp(trace: HandTrace, t0: float, t1: float, x0: float, x1: float, n: int = 11) -> None:
    for t, x in zip(np.linspace(t0, t1, n), np.linspace(x0, x1, n), strict=True):
        trace.add(float(t), float(x))


def test_reached_at_interpolates_the_crossing() -> None:
    trace = HandTrace()
    ramp(trace, 0.0, 1.0, 0.0, 10.0)  # 10 mm/s, a sample every 0.1 s
    assert trace.reached_at(5.0, +1.0, now_s=2.0) == pytest.approx(0.5)
    assert trace.reached_at(4.25, +1.0, now_s=2.0) == pytest.approx(0.425)
    assert trace.reached_at(10.0, +1.0, now_s=2.0) == pytest.approx(1.0)
    # not there yet (or never known): nothing to measure from but now
    assert trace.reached_at(10.5, +1.0, now_s=2.0) == 2.0
    assert HandTrace().reached_at(1.0, +1.0, now_s=3.0) == 3.0


def test_reached_at_takes_the_last_arrival_and_the_direction() -> None:
    trace = HandTrace()
    ramp(trace, 0.0, 1.0, 0.0, 10.0)
    ramp(trace, 1.1, 2.0, 9.0, 0.0, n=10)  # back down to 0
    ramp(trace, 2.1, 3.0, 1.0, 10.0, n=10)  # and up again
    assert trace.reached_at(5.0, +1.0, now_s=4.0) == pytest.approx(2.5)  # the second pass
    # a retracting step: the hand passes 5 mm on its way down
    trace2 = HandTrace()
    ramp(trace2, 0.0, 1.0, 10.0, 0.0)
    assert trace2.reached_at(5.0, -1.0, now_s=2.0) == pytest.approx(0.5)
    assert trace2.reached_at(-1.0, -1.0, now_s=2.0) == 2.0


def test_reached_at_a_resting_hand_is_when_it_arrived() -> None:
    trace = HandTrace()
    ramp(trace, 0.0, 0.4, 0.0, 4.0, n=5)
    for k in range(1, 11):  # rests at 4 mm for a second
        trace.add(0.4 + 0.1 * k, 4.0)
    assert trace.reached_at(4.0, +1.0, now_s=1.4) == pytest.approx(0.4)


def test_limits_are_motion_plus_wire_and_chain_one_step_at_a_time() -> None:
    cols = {"master_v_mm_s": np.array([10.0, 10.0, 0.1]), "sent_mm": np.array([5.0, -5.0, 1.0])}
    floor = step_limits_s(
        cols,
        accel_mm_s2=200.0,
        decel_mm_s2=200.0,
        min_speed_mm_s=0.5,
        max_speed_mm_s=50.0,
        wire_s=0.01,
    )
    assert floor[0] == pytest.approx(0.5 + 0.05 + 0.01)  # cruise + the two ramps' extra
    assert floor[1] == pytest.approx(floor[0])
    assert floor[2] == pytest.approx(Trapezoid(1.0, 0.5, 200.0, 200.0).duration + 0.01)
    # the hand reaches targets 0.5 s apart; each step takes 0.56 s: the queue builds up
    reached = np.array([0.5, 1.0, 1.5])
    limit = np.array([0.56, 0.56, 0.56])
    queued = queued_limits_s(reached, limit, np.array([0, 0, 0]))
    assert queued == pytest.approx([0.56, 0.62, 0.68])
    # a new run starts with an idle slave
    assert queued_limits_s(reached, limit, np.array([0, 1, 1]))[1] == pytest.approx(0.56)


def test_loopback_logs_the_lag_of_every_step(tmp_path: Path) -> None:
    summary, cols = rcs_loopback(tmp_path, "--distance-mm", "20", "--step-mm", "5")
    lag_ms, rtt_ms = cols["lag_ms"], cols["rtt_ms"]
    assert np.isfinite(lag_ms).all() and lag_ms.size == 4
    # the hand reached a target no later than the step was sent, so the lag is at least the
    # step's round trip (wall time, x10 in the simulated clock the lag is counted in)
    assert (lag_ms >= rtt_ms * 10.0 * 0.99 - 1.0).all()
    # and at least the move itself: 5 mm at 10 mm/s
    assert (lag_ms >= 500.0).all()
    assert summary["tracking_lag_ms_p50"] == pytest.approx(np.percentile(lag_ms, 50))
    assert summary["tracking_lag_ms_max"] == pytest.approx(lag_ms.max())
    # the hand keeps going while the slave works: the slave trails it, but ends where it is
    assert np.abs(cols["trail_mm"][:-1]).max() > 1.0
    assert abs(cols["trail_mm"][-1]) < 0.1
    assert summary["trail_mm_max"] == pytest.approx(np.abs(cols["trail_mm"]).max())


def test_the_gap_between_steps_counts_only_steps_that_kept_the_slave_busy() -> None:
    """ack(n+1) − ack(n) − the slave's own time for step n+1, for steps cut before (or within
    the slack of) the previous ack; a step cut while the slave was idle says nothing."""
    from tools.bench.tracking import between_steps_s

    ack = np.array([1.0, 1.5, 2.003, 5.0])
    cut = np.array([0.5, 1.0, 1.505, 4.0])  # the last was cut long after the previous ack
    total = np.array([0.5, 0.497, 0.5, 0.5])
    runs = np.zeros(4, dtype=int)
    assert between_steps_s(ack, cut, total, runs) == pytest.approx([0.003, 0.003])
    assert between_steps_s(ack, cut, total, np.array([0, 0, 1, 1])) == pytest.approx([0.003])
