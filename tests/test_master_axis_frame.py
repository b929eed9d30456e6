"""The axis position frame and what the master makes of travel it gave up: the one place that
says where the slave is told to go, what was sent, what will never be sent, and why."""

from __future__ import annotations

import pytest

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.motion.sim import ProfileMotionSource
from firmware_shims.world.profiles import UniformProfile
from master_daemon.axis_frame import AxisFrame
from master_daemon.config import MasterConfig
from master_daemon.teleop import Teleoperation
from protocol.messages import Axis


def test_travel_splits_into_sent_given_up_and_pending() -> None:
    frame = AxisFrame()
    frame.anchor(40.0)  # the slave's target at the handshake
    frame.commit(5.0)
    frame.give_up(2.0, "OUT_OF_LIMITS")
    assert frame.pending(10.0) == pytest.approx(3.0)
    assert frame.target_mu(3.0) == pytest.approx(48.0)  # 40 + 5 sent + 3
    assert frame.master_mu(10.0) == pytest.approx(48.0)  # the knob, in the slave's frame
    assert frame.rebase(12.0, "SLAVE_RESTARTED") == pytest.approx(5.0)
    assert frame.pending(12.0) == 0.0 and frame.epoch == 1
    # a new slave at 15 mm: the sent travel continues from its target
    frame.anchor(15.0)
    assert frame.target_mu(1.0) == pytest.approx(16.0)
    assert frame.lost_mu == {"OUT_OF_LIMITS": 2.0, "SLAVE_RESTARTED": 5.0}
    # travel given up in both directions adds up as magnitude, not as a signed sum
    frame.give_up(-2.0, "OUT_OF_LIMITS")
    assert frame.lost_mu["OUT_OF_LIMITS"] == pytest.approx(4.0)
    assert frame.lost_total_mu(exclude=("OUT_OF_LIMITS",)) == pytest.approx(5.0)


def _teleop() -> Teleoperation:
    clock = ScaledClock(1.0)
    return Teleoperation(
        MasterConfig(exit_when_done=True), ProfileMotionSource(UniformProfile(10.0), clock), clock
    )


def test_motion_given_up_with_the_clamp_open_is_deliberate() -> None:
    teleop = _teleop()
    teleop.segmenters[Axis.TRANSLATION].frame.give_up(4.0, "CLAMP_OPEN")
    assert teleop.outcome() == (0, "")


@pytest.mark.parametrize("why", ["OUT_OF_LIMITS", "FAULT", "SLAVE_RESTARTED", "GAVE_UP"])
def test_any_other_travel_not_executed_fails_a_scripted_run(why: str) -> None:
    teleop = _teleop()
    teleop.segmenters[Axis.TRANSLATION].frame.give_up(4.0, "CLAMP_OPEN")
    teleop.segmenters[Axis.ROTATION].frame.give_up(-12.5, why)
    code, line = teleop.outcome()
    assert code == 1 and "\n" not in line
    assert (
        line == f"commanded travel not executed: 12.500 deg of rotation not executed ({why} 12.500)"
    )


def test_a_step_in_flight_ends_executed_refused_or_recalled() -> None:
    """What the teleoperation says of each step it sent, and where the travel goes."""
    frame = AxisFrame()
    frame.anchor(40.0)
    for delta in (5.0, 2.0, 1.0):
        frame.dispatch(delta)
    assert frame.in_flight_mu == pytest.approx(8.0)
    assert frame.commanded_mu == pytest.approx(48.0)  # behind every step in flight
    frame.executed(5.0)  # acknowledged: it moved the slave
    frame.refused(2.0, "OUT_OF_LIMITS")  # never moves it
    frame.recall(1.0)  # the slave lost it: pending again
    assert frame.in_flight_mu == 0.0 and frame.sent_mu == pytest.approx(5.0)
    assert frame.pending(8.0) == pytest.approx(1.0)
    assert frame.commanded_mu == pytest.approx(45.0)
    frame.give_up(1 / 3, "FAULT")
    assert frame.lost_rounded(3) == {"OUT_OF_LIMITS": 2.0, "FAULT": 0.333}
    assert frame.lost_why() == "FAULT 0.333, OUT_OF_LIMITS 2.000"
    assert frame.lost_why(exclude=("FAULT",)) == "OUT_OF_LIMITS 2.000"
