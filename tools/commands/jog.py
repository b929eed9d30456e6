"""`rcs jog translation DISTANCE`, `rcs home AXIS`, `rcs zero AXIS [--at MM]`: move the slave's
carriage by hand and find or set its reference, through the running slave daemon. A jog is a
master's step (its soft limits, speed limits, deadman and clamp interlock apply); home and zero
are admin requests (the local admin socket or an admin certificate) that the slave refuses while
a master is in control (they wait up to 5 s for the session of a master that just left to
lapse). Home is a move too: refused with the tool clamp open, and when the home
lies outside the soft limits unless `--past-limits` (then it says it left them). With the slave
stopped, `rcs drive jog|home|zero` talk to the drive directly (docs/slave-hardware.md: what the
AZD-KD offers for homing and zeroing)."""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time

from tools.client import (
    AdminLink,
    ClientError,
    ScriptedMaster,
    add_target_options,
    args_target,
)
from tools.commands import add_json_options, emit_json

JOG_SPEED_MM_S = 5.0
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
    p.add_argument("axis", choices=["translation"], help="the axis to move")
    p.add_argument("distance_mm", type=finite_float, help="signed distance, mm (+ inserts)")
    p.add_argument("--speed-mm-s", type=finite_float, default=JOG_SPEED_MM_S, help="jog speed")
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
        target = start + args.distance_mm
        lo, hi = hello.translation_min_mm, hello.translation_max_mm
        if not lo <= target <= hi:
            raise ClientError(
                f"{target:.6g} mm is outside the soft limits [{lo:g}, {hi:g}] mm; nothing moved"
            )
        speed = min(args.speed_mm_s, hello.max_speed_mm_s)
        await master.move_to(target, speed, hello.max_step_mm, tol_mm=0.02)
        return {
            "from_mm": start,
            "to_mm": master.position_mm,
            "target_mm": target,
            "speed_mm_s": speed,
        }


def run(args: argparse.Namespace) -> int:
    if not math.isfinite(args.distance_mm) or args.distance_mm == 0:
        print("rcs jog: DISTANCE must be a non-zero number of mm", file=sys.stderr)
        return 2
    if not args.speed_mm_s > 0:
        print("rcs jog: --speed-mm-s must be above 0", file=sys.stderr)
        return 2
    try:
        moved = asyncio.run(_jog(args))
    except ClientError as exc:
        why = str(exc)
        if "BUSY" in why:
            why = MASTER_IN_CONTROL.format(what="jog")
        print(f"rcs jog: {why}", file=sys.stderr)
        return 1
    if not emit_json(args, moved, "rcs jog"):
        print(
            f"jogged translation {args.distance_mm:+.3f} mm at {moved['speed_mm_s']:g} mm/s: "
            f"{moved['from_mm']:.3f} → {moved['to_mm']:.3f} mm (measured by the slave)"
        )
    return 0


async def _reference(args: argparse.Namespace) -> tuple[bool, str, float, float]:
    from protocol.messages import Axis, DriveAction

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
