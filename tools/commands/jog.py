"""`rcs jog AXIS DISTANCE`, `rcs home AXIS`, `rcs zero AXIS [--at MM|DEG]`: move the slave's
carriage (translation, mm) or the tool's pulley (rotation, degrees) by hand and find or set
their reference, through the running slave daemon. A jog is a master's steps (the axis's soft
limits, step and speed limits, the deadman; the clamp interlock on translation only: rotating
the tool does not let it slip). A target past the axis's soft limits is refused before anything
moves (a slave that does not tell the rotation's limits refuses the step that would leave them:
the rotation jog then stops at the last step inside and says where). Home and zero are admin
requests (the local admin socket or an admin certificate) that the slave refuses while a master
is in control (they wait up to 5 s for the session of a master that just left to lapse). Home
is a move too: the translation's refused with the tool clamp open, and either axis's when the
home lies outside the soft limits unless `--past-limits` (then it says it left them). With the
slave stopped, `rcs drive jog|home|zero` talk to the drive directly (docs/slave-hardware.md:
what the AZD-KD offers for homing and zeroing)."""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time

from protocol.messages import (
    AckReason,
    AckStatus,
    Axis,
    HeartbeatAck,
    Step,
    StepAck,
    StepMode,
)
from tools.client import (
    AdminLink,
    ClientError,
    ScriptedMaster,
    add_target_options,
    args_target,
)
from tools.commands import add_json_options, emit_json

JOG_SPEED_MM_S = 5.0
JOG_SPEED_DEG_S = 30.0
#: a rotation jog's largest step, deg (half the rotation's default max_step): a slave that
#: allows less refuses it as too large, unexecuted, and the jog halves its steps
ROTATION_STEP_DEG = 45.0
ROTATION_STEP_MIN_DEG = 0.5
#: a rotation jog ends within this of its goal: one of the AZ's 0.36° motor steps (the
#: rotation's default gearing), a little more
ROTATION_TOL_DEG = 0.4
#: a rotation jog's steps at most (a jog across the default ±3600° is 160 steps of 45°)
ROTATION_STEPS_MAX = 2000
#: the slave refuses to re-reference a drive while a master's session may still resume (for a
#: link timeout after that master left, e.g. right after `rcs jog`): home and zero wait it out
SESSION_LIVE = "a master session is live"
SESSION_WAIT_S = 5.0
#: what frees a slave a master holds: ending that master (a Stop only halts and latches)
MASTER_IN_CONTROL = (
    "a master is in control of the slave: end that master (on the operator's Pi: "
    "systemctl stop rcs-master, or end its rcs loopback run), then {what} (rcs stop would only "
    "halt the motion and latch STOPPED)"
)


def finite_float(text: str) -> float:
    """argparse type: a finite number (nan and inf are refused in one line)."""
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "jog",
        help="move the slave's carriage by hand, through the slave daemon",
        description=__doc__,
    )
    p.add_argument("axis", choices=["translation", "rotation"], help="the axis to move")
    p.add_argument(
        "distance",
        type=finite_float,
        help="signed distance: mm for translation (+ inserts), degrees for rotation",
    )
    p.add_argument(
        "--speed-mm-s", type=finite_float, default=JOG_SPEED_MM_S, help="translation jog speed"
    )
    p.add_argument(
        "--speed-deg-s", type=finite_float, default=JOG_SPEED_DEG_S, help="rotation jog speed"
    )
    add_target_options(p)
    add_json_options(p, "where the carriage went")
    p.set_defaults(func=run)
    for name, help_text in (
        ("home", "return an axis to its home, through the slave daemon"),
        ("zero", "make an axis's present position its reference (home)"),
    ):
        q = sub.add_parser(name, help=help_text, description=__doc__)
        q.add_argument("axis", choices=["translation", "rotation"], help="the axis")
        if name == "home":
            q.add_argument(
                "--past-limits",
                action="store_true",
                help="home even when the home lies outside the soft limits (it says so)",
            )
        if name == "zero":
            q.add_argument(
                "--at",
                type=finite_float,
                default=0.0,
                help="the value the present position becomes (mm or degrees)",
            )
        add_target_options(q)
        add_json_options(q, "the axis's position before and after")
        q.set_defaults(func=run_reference)


async def _jog(args: argparse.Namespace) -> dict[str, float]:
    async with ScriptedMaster(args_target(args)) as master:
        hello = master.hello
        assert hello is not None
        start = master.position_mm
        target = start + args.distance
        _within_soft_limits(target, (hello.translation_min_mm, hello.translation_max_mm), "mm")
        speed = min(args.speed_mm_s, hello.max_speed_mm_s)
        await master.move_to(target, speed, hello.max_step_mm, tol_mm=0.02)
        return {
            "from_mm": start,
            "to_mm": master.position_mm,
            "target_mm": target,
            "speed_mm_s": speed,
        }


def _within_soft_limits(target: float, limits: tuple[float, float] | None, unit: str) -> None:
    """Refuse a jog whose target is past the soft limits, before anything moves (None: the
    slave did not say; its own check on each step stands)."""
    if limits is None:
        return
    lo, hi = limits
    if not lo <= target <= hi:
        raise ClientError(
            f"{target:.6g} {unit} is outside the soft limits [{lo:g}, {hi:g}] {unit}; nothing moved"
        )


async def _rotation_step(master: ScriptedMaster, delta_deg: float, v_deg_s: float) -> StepAck:
    """One rotation step from the slave's commanded rotation (ScriptedMaster.step is the
    translation's); the master's view of the rotation follows the ack."""
    target_deg = master.rotation_commanded_deg + delta_deg
    step = Step(
        axis=Axis.ROTATION,
        mode=StepMode.VARYING,
        delta_mu=delta_deg,
        target_mu=target_deg,
        master_v_mu_s=math.copysign(v_deg_s, delta_deg),
        master_mu=target_deg,
    )
    master.send_bytes(master.session.send_action(step))
    while True:
        msg = await master.receive((StepAck, HeartbeatAck), 60.0)
        if isinstance(msg, StepAck):
            master.rotation_deg = msg.slave_after_mu
            if msg.status is AckStatus.DONE:
                master.rotation_commanded_deg += msg.cmd_delta_mu
            return msg


async def _jog_rotation(args: argparse.Namespace) -> dict[str, float]:
    """Steps towards the goal from where the slave measures the rotation, each at most
    `ROTATION_STEP_DEG` and the slave's `max_step_deg`, until within `ROTATION_TOL_DEG`, past
    it (never back: the belt's play would make a reversal overshoot) or a step gets no nearer.
    The slave checks each step against the rotation's limits; a refused step ends the jog where
    the rotation is, and says so."""
    async with ScriptedMaster(args_target(args)) as master:
        start = master.rotation_deg
        if not math.isfinite(start):
            raise ClientError("the slave has no measured rotation yet (rcs status); nothing moved")
        target = start + args.distance
        hello = master.hello
        assert hello is not None
        _within_soft_limits(target, hello.rotation_limits(), "deg")
        step_deg = min(ROTATION_STEP_DEG, hello.max_step_deg or ROTATION_STEP_DEG)
        sign = math.copysign(1.0, args.distance)
        done_n = 0
        for n in range(ROTATION_STEPS_MAX):
            err = target - master.rotation_deg
            if n and (abs(err) <= ROTATION_TOL_DEG or err * sign < 0):
                break  # there, or past it: a correction back would only take up the play
            ack = await _rotation_step(master, sign * min(step_deg, abs(err)), args.speed_deg_s)
            if ack.status is AckStatus.DONE:
                done_n += 1
                if abs(target - master.rotation_deg) > abs(err) - ROTATION_TOL_DEG / 4:
                    break  # a step that got no nearer (stiction, the belt's play)
                continue
            if ack.reason is AckReason.STEP_TOO_LARGE and step_deg / 2 >= ROTATION_STEP_MIN_DEG:
                step_deg /= 2
                continue
            refused = ack.status is AckStatus.REJECTED  # else FAULT: the drive may have moved
            moved = (
                "nothing moved"
                if refused and not done_n
                else f"stopped at {master.rotation_deg:.3f} deg (from {start:.3f} deg)"
            )
            what = "refused" if refused else "faulted on"
            hint = " (lower --speed-deg-s)" if ack.reason is AckReason.SPEED_OUT_OF_RANGE else ""
            raise ClientError(
                f"the slave {what} a rotation step: {ack.reason.name} {ack.detail}{hint}; {moved}"
            )
        return {
            "from_deg": start,
            "to_deg": master.rotation_deg,
            "target_deg": target,
            "speed_deg_s": args.speed_deg_s,
        }


def run(args: argparse.Namespace) -> int:
    rotation = args.axis == "rotation"
    unit = "deg" if rotation else "mm"
    if not math.isfinite(args.distance) or args.distance == 0:
        print(f"rcs jog: DISTANCE must be a non-zero number of {unit}", file=sys.stderr)
        return 2
    speed_option = "--speed-deg-s" if rotation else "--speed-mm-s"
    if not (args.speed_deg_s if rotation else args.speed_mm_s) > 0:
        print(f"rcs jog: {speed_option} must be above 0", file=sys.stderr)
        return 2
    try:
        moved = asyncio.run(_jog_rotation(args) if rotation else _jog(args))
    except ClientError as exc:
        why = str(exc)
        if "BUSY" in why:
            why = MASTER_IN_CONTROL.format(what="jog")
        print(f"rcs jog: {why}", file=sys.stderr)
        return 1
    if not emit_json(args, moved, "rcs jog"):
        print(
            f"jogged {args.axis} {args.distance:+.3f} {unit} at {moved[f'speed_{unit}_s']:g} "
            f"{unit}/s: {moved[f'from_{unit}']:.3f} → {moved[f'to_{unit}']:.3f} {unit} "
            "(measured by the slave)"
        )
    return 0


async def _reference(args: argparse.Namespace) -> tuple[bool, str, float, float]:
    from protocol.messages import DriveAction

    action = DriveAction.ZERO
    if args.command == "home":
        action = DriveAction.HOME_PAST_LIMITS if args.past_limits else DriveAction.HOME
    deadline = time.monotonic() + SESSION_WAIT_S
    async with AdminLink(args_target(args)) as admin:
        while True:
            ack = await admin.drive(Axis[args.axis.upper()], action, getattr(args, "at", 0.0))
            if ack.ok or SESSION_LIVE not in ack.detail or time.monotonic() > deadline:
                break
            await asyncio.sleep(0.1)  # a master that just left (`rcs jog`): its session lapses
    return ack.ok, ack.detail, ack.before_mu, ack.after_mu


def run_reference(args: argparse.Namespace) -> int:
    try:
        ok, detail, before, after = asyncio.run(_reference(args))
    except ClientError as exc:
        print(f"rcs {args.command}: {exc}", file=sys.stderr)
        return 1
    if not ok:
        if "a master is in control" in detail:
            detail = MASTER_IN_CONTROL.format(what=f"rcs {args.command}")
        print(f"rcs {args.command}: {detail}", file=sys.stderr)
        return 1
    unit = "mm" if args.axis == "translation" else "deg"
    if emit_json(
        args, {"axis": args.axis, "before": before, "after": after}, f"rcs {args.command}"
    ):
        return 0
    if args.command == "home":
        past = " — past the soft limits, as --past-limits allowed" if args.past_limits else ""
        print(f"homed {args.axis}: {before:.3f} → {after:.3f} {unit} (measured by the slave){past}")
    else:
        print(
            f"zeroed {args.axis}: the position that read {before:.3f} {unit} now reads "
            f"{after:.3f} {unit}, and is the home"
        )
    return 0
