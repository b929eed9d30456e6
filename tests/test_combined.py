"""The combined step (both axes at once): its messages and place in the state table, the
version refusal over real sockets both ways, and the executor (all-or-nothing refusal, one
axis's fault halting both, the two drives moving concurrently in simulated time)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from strategies import ack_for, hello_ack
from test_slave_server import LIMITS, CountingDrive, RawClient, make_server

from firmware_shims.clamp.sim import SimClamp
from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive import DriveFault, FaultReason, MoveResult
from firmware_shims.motion.sim import ProfileMotionSource
from firmware_shims.world.plant import baseline_plant
from firmware_shims.world.profiles import UniformProfile
from master_daemon.config import MasterConfig
from master_daemon.teleop import Teleoperation
from protocol import FrameDecoder, MasterSession, Reason
from protocol.errors import ProtocolError
from protocol.frame import VERSION, encode_frame
from protocol.messages import (
    AckReason,
    AckStatus,
    Axis,
    Error,
    Hello,
    HelloAck,
    Move,
    MoveAck,
    Step,
    StepAck,
)
from protocol.session import ExecuteAction, SlaveSession, StepLedger
from protocol.state import State
from slave_daemon.compensation import IdentityCompensator
from slave_daemon.executor import AxisLimits, AxisRunner, StepExecutor

pytestmark = pytest.mark.timeout(30)

ROT_LIMITS = AxisLimits(-360, 360, 90, 1, 360)


def move(dx: float = 2.0, dr: float = 10.0, x0: float = 15.0, r0: float = 0.0) -> Move:
    return Move(
        translation_delta_mm=dx,
        translation_target_mm=x0 + dx,
        translation_v_mm_s=10.0,
        rotation_delta_deg=dr,
        rotation_target_deg=r0 + dr,
        rotation_v_deg_s=60.0,
    )


def done_parts(m: Move) -> dict[Axis, StepAck]:
    """Each part of `m` acknowledged as done, moved as asked."""
    return {axis: ack_for(step) for axis, step in m.parts().items()}


# -- messages and the table -------------------------------------------------------------------
def test_move_and_its_ack_round_trip_and_split_into_their_axes() -> None:
    m = move()
    dec = FrameDecoder()
    dec.feed(encode_frame(m, session_id=7, seq=3))
    frame = dec.next_frame()
    assert frame is not None and frame.message == m and frame.seq == 3
    assert Move.of(m.part(Axis.TRANSLATION), m.part(Axis.ROTATION)) == m
    assert m.part(Axis.ROTATION).delta_mu == 10.0 and m.part(Axis.ROTATION).axis is Axis.ROTATION
    parts = done_parts(m)
    ack = MoveAck.of(parts, status=AckStatus.DONE, move_ms=6.0)
    dec.feed(encode_frame(ack, session_id=7, seq=3))
    frame = dec.next_frame()
    assert frame is not None and frame.message == ack
    assert ack.part(Axis.ROTATION) == parts[Axis.ROTATION]
    with pytest.raises(ValueError):
        Move.of(m.part(Axis.ROTATION), m.part(Axis.TRANSLATION))


def test_a_move_is_one_action_one_ledger_entry_and_one_ack() -> None:
    client = MasterSession(0x55)
    slave = SlaveSession(StepLedger())
    (_hello,) = slave.receive_data(client.connect())
    slave.admit()
    ack0 = hello_ack()
    client.receive_data(slave.send(ack0))
    (event,) = slave.receive_data(client.send_action(move()))
    assert isinstance(event, ExecuteAction) and isinstance(event.action, Move)
    assert client.state is State.OUTSTANDING and slave.state is State.OUTSTANDING
    assert not client.can_send_action  # window 1: nothing behind it
    m = event.action
    parts = done_parts(m)
    (acked,) = client.receive_data(
        slave.send(MoveAck.of(parts, status=AckStatus.DONE), seq=event.seq)
    )
    assert isinstance(acked.message, MoveAck) and client.state is State.READY
    assert slave.ledger.last_executed_seq == event.seq and not client.unacked
    # a StepAck for a Move is refused: the ack must be of the action's own type
    client2 = MasterSession(0x56)
    slave2 = SlaveSession(StepLedger())
    slave2.receive_data(client2.connect())
    slave2.admit()
    client2.receive_data(slave2.send(ack0))
    (event2,) = slave2.receive_data(client2.send_action(move()))
    with pytest.raises(ProtocolError):
        slave2.send(parts[Axis.TRANSLATION], seq=event2.seq)


# -- the version, over real sockets both ways -----------------------------------------------
async def test_the_slave_refuses_an_old_master_in_its_own_version_naming_both() -> None:
    server, _drive = await make_server()
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        writer.write(encode_frame(Hello(), session_id=0x99, version=2))  # a version-2 master
        data = await asyncio.wait_for(reader.read(65536), 5)
        assert data[2] == 2  # answered in the old peer's own version: it can read why
        reason, detail = Error.decode_payload(data[22:-4]).model_dump().values()
        assert reason is Reason.BAD_VERSION
        assert "version 2" in detail and f"speaks {VERSION}" in detail
        assert await asyncio.wait_for(reader.read(65536), 5) == b""  # and closed
        writer.close()
        assert server.stats.reasons == {"BAD_VERSION": 1}
    finally:
        await server.close()


async def test_the_master_refuses_an_old_slave_in_one_line_without_retrying() -> None:
    from firmware_shims.daemon.config import LinkConfig
    from master_daemon.config import ReconnectConfig
    from master_daemon.link import SlaveLink

    hellos = 0

    async def old_slave(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal hellos
        await reader.read(65536)
        hellos += 1
        detail = f"version {VERSION} (speak 2)"  # what a version-2 slave says
        writer.write(
            encode_frame(Error(reason=Reason.BAD_VERSION, detail=detail), session_id=0, version=2)
        )
        await writer.drain()
        writer.close()

    server = await asyncio.start_server(old_slave, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    link = SlaveLink(
        LinkConfig(host="127.0.0.1", port=port, plaintext=True),
        ReconnectConfig(initial_s=0.01, give_up_after_s=5.0),
    )

    class Peer:
        done = False

    try:
        code = await asyncio.wait_for(link.run(Peer()), 10)  # type: ignore[arg-type]
    finally:
        server.close()
    assert code == 1 and hellos == 1  # refused once, never retried
    assert link.failure is not None and "\n" not in link.failure
    assert "version 2" in link.failure and f"this master speaks {VERSION}" in link.failure


# -- the executor -----------------------------------------------------------------------------
class RecordingDrive(CountingDrive):
    """Records when each move starts and ends, in simulated time (the clock's)."""

    events: list[tuple[str, Axis, float]]

    async def move_absolute(self, target_mu: float, speed_mu_s: float) -> MoveResult:
        self.events.append(("start", self.axis, self.clock.now()))
        try:
            return await super().move_absolute(target_mu, speed_mu_s)
        finally:
            self.events.append(("end", self.axis, self.clock.now()))


async def make_executor() -> tuple[StepExecutor, RecordingDrive, RecordingDrive]:
    clock = ScaledClock(20.0)
    events: list[tuple[str, Axis, float]] = []
    t = RecordingDrive(Axis.TRANSLATION, baseline_plant(0.0), clock=clock, start_mu=15.0)
    r = RecordingDrive(Axis.ROTATION, baseline_plant(0.0), clock=clock)
    t.events = r.events = events
    executor = StepExecutor(
        {
            Axis.TRANSLATION: AxisRunner(t, LIMITS, IdentityCompensator()),
            Axis.ROTATION: AxisRunner(r, ROT_LIMITS, IdentityCompensator()),
        },
        SimClamp(clock),
    )
    await executor.start()
    return executor, t, r


async def test_both_drives_move_concurrently_and_one_ack_says_both() -> None:
    executor, t, r = await make_executor()
    ack = await executor.execute_move(move(dx=2.0, dr=10.0))
    assert ack.status is AckStatus.DONE and executor.steps_done == 1
    assert executor.status()["steps"]["combined"] == 1
    assert (t.moves, r.moves) == (1, 1)
    assert ack.translation_after_mm == pytest.approx(17.0, abs=0.05)
    assert ack.rotation_after_deg == pytest.approx(10.0, abs=0.05)
    times = {(kind, axis): at for kind, axis, at in t.events}
    # the second drive's move starts before the first completes (simulated time)
    assert times["start", Axis.ROTATION] < times["end", Axis.TRANSLATION]
    assert times["start", Axis.TRANSLATION] < times["end", Axis.ROTATION]
    # the two parts are the axes' own steps: the slave's frame moved on both
    assert executor.axes[Axis.ROTATION].target_mu == pytest.approx(10.0)
    assert executor.axes[Axis.TRANSLATION].target_mu == pytest.approx(17.0)


@pytest.mark.parametrize(
    ("change", "axis", "reason"),
    [
        ({"rotation_delta_deg": 120.0}, Axis.ROTATION, AckReason.STEP_TOO_LARGE),
        ({"rotation_v_deg_s": 400.0}, Axis.ROTATION, AckReason.SPEED_OUT_OF_RANGE),
        ({"translation_delta_mm": -3.0}, Axis.TRANSLATION, AckReason.OUT_OF_LIMITS),
        ({"translation_v_mm_s": 80.0}, Axis.TRANSLATION, AckReason.SPEED_OUT_OF_RANGE),
    ],
)
async def test_a_move_is_refused_all_or_nothing(
    change: dict[str, float], axis: Axis, reason: AckReason
) -> None:
    executor, t, r = await make_executor()
    ack = await executor.execute_move(move().model_copy(update=change))
    assert ack.status is AckStatus.REJECTED and ack.reason is reason and ack.axis is axis
    assert (t.moves, r.moves) == (0, 0)  # neither axis moved
    assert ack.translation_status is ack.rotation_status is AckStatus.REJECTED
    assert axis.name.lower() in ack.detail and executor.fault is None


async def test_the_clamp_interlock_refuses_the_whole_move() -> None:
    executor, t, r = await make_executor()
    await executor.clamp.set_closed(False)
    ack = await executor.execute_move(move())
    assert ack.reason is AckReason.CLAMP_OPEN and ack.axis is Axis.TRANSLATION
    assert (t.moves, r.moves) == (0, 0)  # not even the rotation, which alone may turn
    # a rotation-only step still may
    step = Step(axis=Axis.ROTATION, delta_mu=5.0, target_mu=5.0, master_v_mu_s=30.0)
    assert (await executor.execute_step(step)).status is AckStatus.DONE


async def test_one_axis_faulting_halts_both_and_the_ack_says_which() -> None:
    executor, t, r = await make_executor()
    r.fail_next = DriveFault(FaultReason.DRIVE_ALARM, "overload", alarm_code=0x30)
    ack = await executor.execute_move(move(dx=8.0, dr=10.0))
    assert ack.status is AckStatus.FAULT and ack.axis is Axis.ROTATION
    assert ack.reason is AckReason.DRIVE_ALARM and ack.alarm_code == 0x30
    assert ack.rotation_reason is AckReason.DRIVE_ALARM
    # the translation was moving: halted at once (STOPPED), not left to complete
    assert t.stops >= 1 and ack.translation_status is AckStatus.FAULT
    assert ack.translation_reason is AckReason.STOPPED
    assert ack.translation_after_mm < 15.0 + 8.0 - 0.5
    assert executor.fault is not None and executor.fault.axis is Axis.ROTATION
    assert "overload" in ack.detail and executor.steps_fault == 1
    # latched: the next move is refused untouched until a reset
    again = await executor.execute_move(move(x0=ack.translation_after_mm))
    assert again.reason is AckReason.FAULT_LATCHED and (t.moves, r.moves) == (1, 1)


async def test_a_following_error_on_one_axis_latches_and_halts_both() -> None:
    executor, t, r = await make_executor()
    runner = executor.axes[Axis.ROTATION]
    executor.axes[Axis.ROTATION] = AxisRunner(
        r, AxisLimits(-360, 360, 90, 1, 360, following_error_mu=0.01), IdentityCompensator()
    )
    executor.axes[Axis.ROTATION].position_mu = runner.position_mu + 1.0  # measured off by 1°
    executor.axes[Axis.ROTATION].command_mu = runner.command_mu
    executor.axes[Axis.ROTATION].target_mu = runner.target_mu
    ack = await executor.execute_move(move())
    assert ack.status is AckStatus.FAULT and ack.axis is Axis.ROTATION
    assert ack.reason is AckReason.FOLLOWING_ERROR
    assert (t.moves, r.moves) == (0, 0)  # predicted: nothing sent on either axis
    assert t.stops >= 1 and r.stops >= 1
    # the translation never moved: its travel is refused, never counted as executed
    assert ack.translation_status is AckStatus.REJECTED
    assert ack.translation_reason is AckReason.FAULT_LATCHED


# -- the master: segmentation into combined steps ---------------------------------------------
def _teleop(**cfg: object) -> Teleoperation:
    clock = ScaledClock(1.0)
    config = MasterConfig(**cfg)  # type: ignore[arg-type]
    source = ProfileMotionSource(UniformProfile(10.0), clock)
    return Teleoperation(config, source, clock)


def _hand(teleop: Teleoperation, x_mm: float, r_deg: float, t_s: float) -> None:
    """The hand from 0 to (`x_mm`, `r_deg`) in 0.5 s, then still until `t_s`."""
    for i in range(51):
        t = i / 100
        teleop.segmenters[Axis.TRANSLATION].update(t, x_mm * min(1.0, t / 0.5))
        teleop.segmenters[Axis.ROTATION].update(t, r_deg * min(1.0, t / 0.5))
    teleop.segmenters[Axis.TRANSLATION].update(t_s, x_mm)
    teleop.segmenters[Axis.ROTATION].update(t_s, r_deg)


def test_the_master_sends_both_axes_motion_as_one_combined_step() -> None:
    teleop = _teleop()
    _hand(teleop, 5.0, 12.0, 0.5)  # still moving: the translation's 5 mm step is ready
    teleop.clock.now = lambda: 0.5  # type: ignore[method-assign]
    planned = teleop._plan()
    assert planned is not None and set(planned) == {Axis.TRANSLATION, Axis.ROTATION}
    assert planned[Axis.TRANSLATION].delta_mu == pytest.approx(5.0)
    assert planned[Axis.ROTATION].delta_mu == pytest.approx(12.0)
    # the rotation at the speed the hand turned (12° in 0.5 s), the translation at its own
    assert planned[Axis.ROTATION].master_v_mu_s == pytest.approx(24.0, rel=0.05)


@pytest.mark.parametrize(
    ("cfg", "rotation_deg", "clamp_closed"),
    [
        ({}, 0.3, True),  # less than the rotation's smallest step: it waits
        ({}, 12.0, False),  # the clamp lever open: the translation alone (it is refused)
        ({"combined_steps": False}, 12.0, True),  # one axis at a time, as protocol 2 did
    ],
)
def test_single_steps_when_the_other_axis_has_nothing_to_go_with_it(
    cfg: dict[str, object], rotation_deg: float, clamp_closed: bool
) -> None:
    teleop = _teleop(**cfg)
    teleop.clamp_closed = clamp_closed
    _hand(teleop, 5.0, rotation_deg, 0.5)
    teleop.clock.now = lambda: 0.5  # type: ignore[method-assign]
    planned = teleop._plan()
    assert planned is not None and set(planned) == {Axis.TRANSLATION}


# -- over real sockets and processes -----------------------------------------------------------
async def test_a_scripted_master_sends_combined_steps_and_a_resend_never_moves_twice() -> None:
    from tools.client import ScriptedMaster
    from tools.client.connection import Target

    server, drive = await make_server()
    try:
        async with ScriptedMaster(Target("127.0.0.1", server.port)) as master:
            ack = await master.move(3.0, 10.0, 20.0, 60.0)
            assert isinstance(ack, MoveAck) and ack.status is AckStatus.DONE
            assert master.commanded_mm == pytest.approx(18.0)
            assert master.rotation_commanded_deg == pytest.approx(20.0)
            assert master.rotation_deg == pytest.approx(20.0, abs=0.05)
        moves = drive.moves
        c = RawClient(session_id=0x4242)
        await c.connect(server.port)
        c.writer.write(c.session.send_action(move(2.0, 5.0, x0=18.0, r0=20.0)))
        await c.writer.drain()
        c.close()  # the link cut during the combined step: its ack never arrives
        c.session.connection_lost()
        c2 = RawClient()
        c2.session = c.session  # the same master instance reconnects and resends it
        await c2.connect(server.port)
        resent = c2.session.resend_outstanding()
        assert resent is not None
        c2.writer.write(resent)
        acks = []
        while not acks:
            acks = [f for f in await c2.frames() if isinstance(f.message, MoveAck)]
        c2.close()
        assert acks[0].message.status is AckStatus.DONE and acks[0].seq == 1
        assert drive.moves == moves + 1  # executed once: replayed, or awaited while it ran
        assert server.executor.axes[Axis.ROTATION].target_mu == pytest.approx(25.0)
    finally:
        await server.close()


def test_loopback_with_a_rotate_on_advance_profile_moves_both_axes_at_once(tmp_path) -> None:
    from test_loopback import loopback

    from protocol.steplog import read_steplog

    summary, t = loopback(tmp_path, "--profile", "rotate-advance", "--distance-mm", "30")
    r = read_steplog(tmp_path / "steps.csv", axis="rotation")
    assert summary["steps"] == t["run"].size == 6  # 30 mm in 5 mm steps
    assert summary["combined_steps"] >= 5 and (t["status"] == "DONE").all()
    assert (r["status"] == "DONE").all() and (r["unit"] == "deg").all()
    # each combined step is one action: its two rows share the seq
    assert set(r["seq"][r["combined"] == 1]) <= set(t["seq"])
    # the hand turned 30 deg out and back every 10 mm: at 30 mm it is at 30 deg
    assert r["cmd_mm"].sum() == pytest.approx(30.0, abs=0.02)
    assert np.allclose(r["slave_before_mm"][1:], r["slave_after_mm"][:-1])
    assert r["slave_after_mm"][-1] == pytest.approx(30.0, abs=0.5)  # the drive's own error
    assert t["cmd_mm"].sum() == pytest.approx(30.0, abs=1e-3)


def test_the_steering_hand_turns_the_collector_while_the_knob_travels() -> None:
    from firmware_shims.motion.config import OperatorParams
    from firmware_shims.world.operator_model import build_script

    plain = build_script(OperatorParams(seed=2, targets_mm=[30.0]))
    steer = build_script(OperatorParams(seed=2, targets_mm=[30.0], steer_prob=1.0))
    assert plain.rotation.positions_mm == [0.0, 0.0]  # no steering asked: no rotation at all
    knob, rot = steer.knob, steer.rotation
    turning = [
        (a, b)
        for a, b, x0, x1 in zip(
            rot.times_s, rot.times_s[1:], rot.positions_mm, rot.positions_mm[1:], strict=False
        )
        if x1 != x0 and b > a
    ]
    assert turning  # the collector turns ...
    for a, b in turning:  # ... only while the knob moves (rotate-on-advance / -retract)
        mid = (a + b) / 2
        assert knob.position_at(mid + 1e-3) != knob.position_at(mid - 1e-3)


async def test_a_combined_step_queued_at_window_2_is_checked_at_its_start() -> None:
    from test_lookahead import Client, lookahead_server

    server, drive, _comp = await lookahead_server()
    rot = server.executor.axes[Axis.ROTATION].drive
    assert isinstance(rot, CountingDrive)
    c = Client()
    hello = await c.connect(server.port)
    assert isinstance(hello, HelloAck) and hello.window == 2
    c.send(5.0, 20.0, 10.0)
    c.writer.write(c.session.send_action(move(3.0, 10.0, x0=20.0)))  # queued behind it
    acks: list = []
    while len(acks) < 2:
        acks += [f for f in await c.frames() if isinstance(f.message, StepAck | MoveAck)]
    (s1, a1), (s2, a2) = [(f.seq, f.message) for f in acks]
    assert (s1, s2) == (1, 2) and isinstance(a2, MoveAck) and a2.status is AckStatus.DONE
    assert server.stats.steps_queued == 1 and (drive.moves, rot.moves) == (2, 1)
    # started from where the step before it was measured to end
    assert a2.translation_before_mm == pytest.approx(a1.slave_after_mu)
    # a fault on the running step: the queued combined step finds it latched, neither axis moves
    drive.fail_next = DriveFault(FaultReason.DRIVE_TIMEOUT, "no answer from device 1")
    c.send(1.0, 24.0, 4.0)
    c.writer.write(c.session.send_action(move(1.0, 5.0, x0=24.0, r0=10.0)))
    acks = []
    while len(acks) < 2:
        acks += [f for f in await c.frames() if isinstance(f.message, StepAck | MoveAck)]
    a3, a4 = (f.message for f in acks)
    assert a3.status is AckStatus.FAULT
    assert isinstance(a4, MoveAck) and a4.status is AckStatus.REJECTED
    assert a4.reason is AckReason.FAULT_LATCHED and (drive.moves, rot.moves) == (3, 1)
    c.close()
    await server.close()


async def test_rcs_tools_name_both_versions_when_the_slave_is_older() -> None:
    from protocol.messages import Status, StatusRequest
    from tools.client import ClientError, monitor_call

    async def old_slave(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await reader.read(65536)
        error = Error(reason=Reason.BAD_VERSION, detail=f"version {VERSION} (speak 2)")
        writer.write(encode_frame(error, session_id=0, version=2))
        await writer.drain()
        writer.close()

    server = await asyncio.start_server(old_slave, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        with pytest.raises(ClientError) as info:
            await monitor_call("127.0.0.1", port, StatusRequest(), Status, timeout_s=5.0)
    finally:
        server.close()
    said = str(info.value)
    assert "protocol version 2" in said and f"this tool {VERSION}" in said and "\n" not in said


async def test_a_following_error_measured_after_the_move_latches_and_both_axes_land() -> None:
    class Overshoot(RecordingDrive):
        async def move_absolute(self, target_mu: float, speed_mu_s: float) -> MoveResult:
            done = await super().move_absolute(target_mu, speed_mu_s)
            return MoveResult(done.position_mu + 3.0, done.move_s)

    executor, t, _r = await make_executor()
    over = Overshoot(Axis.TRANSLATION, baseline_plant(0.0), clock=t.clock, start_mu=15.0)
    over.events = t.events
    limits = AxisLimits(15.0, 135.0, 10.0, 0.5, 50.0, following_error_mu=1.0)
    executor.axes[Axis.TRANSLATION] = AxisRunner(over, limits, IdentityCompensator())
    await executor.axes[Axis.TRANSLATION].sync(new_frame=True)
    ack = await executor.execute_move(move(dx=2.0, dr=10.0))
    assert ack.status is AckStatus.FAULT and ack.axis is Axis.TRANSLATION
    assert ack.reason is AckReason.FOLLOWING_ERROR and "hint" in ack.detail
    assert ack.rotation_status is AckStatus.DONE  # it completed: its travel is executed
    # both axes took their measured positions, the one that did not fault included
    assert executor.axes[Axis.TRANSLATION].position_mu == pytest.approx(20.0, abs=0.05)
    assert executor.axes[Axis.ROTATION].position_mu == pytest.approx(10.0, abs=0.05)
    assert executor.axes[Axis.ROTATION].target_mu == pytest.approx(10.0)
    assert executor.fault is not None and executor.fault.axis is Axis.TRANSLATION


async def test_the_deadman_halts_both_axes_of_a_combined_step() -> None:
    server, drive = await make_server(link_timeout_s=0.15, time_scale=1.0)
    rot = server.executor.axes[Axis.ROTATION].drive
    assert isinstance(rot, CountingDrive)
    c = RawClient()
    await c.connect(server.port)
    slow = move(dx=8.0, dr=60.0).model_copy(
        update={"translation_v_mm_s": 2.0, "rotation_v_deg_s": 15.0}
    )
    c.writer.write(c.session.send_action(slow))  # 4 s of motion on both axes, then silence
    with pytest.raises(ConnectionError):  # halted, the silent master closed
        while True:
            await c.frames(timeout=10.0)
    c.session.connection_lost()
    hello = await c.connect(server.port)
    assert isinstance(hello, HelloAck) and hello.resumed and hello.fault
    c.writer.write(c.session.resend_outstanding() or b"")
    (frame,) = await c.frames()
    ack = frame.message
    assert frame.replay and isinstance(ack, MoveAck) and ack.status is AckStatus.FAULT
    assert ack.translation_reason is ack.rotation_reason is AckReason.STOPPED
    assert 15.0 < ack.translation_after_mm < 23.0 and 0.0 < ack.rotation_after_deg < 60.0
    assert drive.stops >= 1 and rot.stops >= 1 and (drive.moves, rot.moves) == (1, 1)
    c.close()
    await server.close()
