"""`rcs status`, `rcs reset`, `rcs stop`: talk to a running slave daemon as a monitor."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from typing import Any

from protocol.messages import Message, Reset, ResetAck, Role, Status, StatusRequest, Stop
from tools.client import ClientError, MonitorClient, add_target_options, args_target, call, role_for
from tools.commands import add_json_options, emit_json
from tools.watch.compensation import axis_compensation
from tools.watch.steps import step_views


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "status",
        help="show the slave's (or with --master the master's) state, "
        "positions, faults, link stats",
    )
    add_target_options(p)
    add_json_options(p, "the status")
    p.add_argument(
        "--master",
        action="store_true",
        help="ask the master daemon's status endpoint instead (encoder counts, "
        "clutch, clamp lever, battery, link to the slave, last steps); --host, "
        "--port and --socket then name the master (default: [status] of the "
        "configuration, else 127.0.0.1:5711)",
    )
    p.set_defaults(func=_status)
    p = sub.add_parser("reset", help="clear the slave's latched fault (after checking the robot)")
    add_target_options(p)
    add_json_options(p, "the slave's answer")
    p.set_defaults(func=_reset)
    p = sub.add_parser("stop", help="halt every slave axis now")
    add_target_options(p)
    add_json_options(p, "what was sent")
    p.add_argument("--reason", default="rcs stop", help="logged by the slave with the stop")
    p.set_defaults(func=_stop)


def _call(args: argparse.Namespace, request: Message, reply_type: type[Message] | None) -> object:
    """One request to the slave; None (after saying why on stderr) when it cannot answer."""
    try:
        target = args_target(args, timeout_s=5.0)
        if role_for(request) is Role.ADMIN:
            target.require_admin()
        return asyncio.run(call(target, request, reply_type))[1] or True
    except ClientError as exc:
        print(f"rcs {args.command}: {exc}", file=sys.stderr)
        return None


def _master_status(args: argparse.Namespace) -> Status | None:
    """One status exchange with the master's endpoint; None (said on stderr) if it failed."""

    async def once() -> Status:
        client = MonitorClient(args_target(args, "master", timeout_s=5.0))
        try:
            return await client.status()
        finally:
            await client.close()

    try:
        return asyncio.run(once())
    except ClientError as exc:
        print(f"rcs {args.command}: {exc}", file=sys.stderr)
        return None


def _status(args: argparse.Namespace) -> int:
    status = _master_status(args) if args.master else _call(args, StatusRequest(), Status)
    if status is None:
        return 1
    assert isinstance(status, Status)
    data = status.model_dump(mode="json")
    data["extra"] = json.loads(data.pop("extra_json") or "{}")
    if emit_json(args, data, f"rcs {args.command}"):
        return 0
    lines = master_lines if args.master else status_lines
    for line in lines(status, data["extra"]):
        print(line)
    return 0


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def _value(v: object) -> str:
    if isinstance(v, bool):
        return _yes(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    if v is None or v == "":
        return "-"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_value(x)}" for k, x in v.items()) or "-"
    return str(v)


def status_lines(status: Status, extra: dict) -> list[str]:
    """The status as a technician reads it: words, units, no raw JSON."""
    force = "no data" if status.force_n is None else f"{status.force_n:.3f} N"
    axes = axis_compensation(extra, status.model_id)
    motion = extra.get("motion") or {}
    combined = f" ({motion['combined_done']} combined)" if "combined_done" in motion else ""
    lines = [
        f"state        {status.state}   master connected: {_yes(status.master_connected)}",
        f"translation  {status.translation_mm:.4f} mm   rotation {status.rotation_deg:.3f} deg",
        f"clamp        {'closed' if status.clamp_closed else 'OPEN'}   force {force}",
        f"model        {status.model_id or '(none)'}"
        + "".join(f"   {a.axis} {a.active or '(none)'}" for a in axes[1:]),
        f"steps        done {status.steps_done}{combined}  rejected {status.steps_rejected}  "
        f"fault {status.steps_fault}  replayed {status.steps_replayed}",
        f"following    translation {_mm(motion.get('following_error_mm'), digits=4)}   rotation "
        f"{_mm(motion.get('following_error_deg'), 'deg')}   (measured − commanded)",
        f"link         frames rejected {status.frames_rejected}  deadman trips "
        f"{status.deadman_trips}  uptime {status.uptime_s:.0f} s",
    ]
    lines += [f"WARNING      {a.no_fit()}" for a in axes if a.no_fit()]
    if status.state == "fault":
        lines += [
            f"FAULT        {status.fault_reason.name} alarm {status.alarm_code:#x}: "
            f"{status.fault_detail}",
            "             check the robot, then: rcs reset",
        ]
    for section, values in extra.items():
        if section == "motion":  # on the steps and following lines above
            continue
        if (
            isinstance(values, dict)
            and values
            and all(isinstance(v, dict) for v in values.values())
        ):
            for name, sub in values.items():  # e.g. drives: one line per axis
                lines.append(f"{section + ' ' + name:<12} {_value(sub)}")
        else:
            lines.append(f"{section:<12} {_value(values)}")
    return lines


def _mm(v: object, unit: str = "mm", digits: int = 3) -> str:
    return "-" if not isinstance(v, int | float) else f"{v:.{digits}f} {unit}"


def master_lines(status: Status, extra: dict) -> list[str]:
    """The master's status as a technician reads it (the encoder counts for calibration)."""
    handle, knob = extra.get("handle") or {}, extra.get("knob") or {}
    teleop, link = extra.get("teleop") or {}, extra.get("link") or {}
    lever = handle.get("lever")
    lever_text = f"lever {lever} ({_mm(handle.get('lever_v'), 'V', 2)})" if lever else "no lever"
    battery = handle.get("battery_v")
    lines = [
        f"state        {status.state}   connected to the slave: {_yes(status.master_connected)}"
        f" ({link.get('slave', '?')})",
        f"hand         {status.translation_mm:.4f} mm   rotation {status.rotation_deg:.3f} deg "
        f"(the slave's frame)   slave at {_mm(knob.get('slave_mm'), digits=4)}",
        f"knob         {_mm(knob.get('translation_mm'), digits=4)}   "
        f"{_mm(knob.get('rotation_deg'), 'deg')}   clutch "
        f"{'engaged' if knob.get('clutch_engaged') else 'released'}",
        f"encoders     translation {_value(handle.get('translation_counts'))} counts   rotation "
        f"{_value(handle.get('rotation_counts'))} counts   errors "
        f"{_value(handle.get('encoder_errors'))}",
        f"clamp        {'closed' if status.clamp_closed else 'OPEN'}   {lever_text}",
        f"battery      {_mm(battery, 'V', 2)} {handle.get('battery') or ''}".rstrip(),
        f"force        {'no data' if status.force_n is None else f'{status.force_n:.3f} N'}"
        f"   indicator {_value(handle.get('force_dac'))}/255",
        f"steps        sent {_value(teleop.get('steps_sent'))} "
        f"({_value(teleop.get('combined_sent'))} combined)  done {status.steps_done}  "
        f"rejected {status.steps_rejected}  fault {status.steps_fault}",
        f"timing       round trip {_mm(teleop.get('rtt_ms'), 'ms', 1)} (mean "
        f"{_mm(teleop.get('rtt_mean_ms'), 'ms', 1)})   tracking lag "
        f"{_mm(teleop.get('lag_ms'), 'ms', 1)}",
        f"link         session {link.get('session', '-')}   heartbeat rtt "
        f"{_mm(link.get('heartbeat_rtt_ms'), 'ms', 2)}   outages {_value(link.get('outages'))}"
        f"   reconnects {_value(link.get('reconnects'))}",
        f"lost travel  {_value(teleop.get('lost_mm'))}",
    ]
    limits = link.get("limits") or {}
    lines.append(
        f"limits       translation {_limits(limits.get('translation_mm'), 'mm')}   rotation "
        f"{_limits(limits.get('rotation_deg'), 'deg')}"
    )
    for step in step_views(extra.get("steps") or [])[-5:]:
        parts = "  ".join(
            f"{p.axis} cmd {_mm(p.cmd, p.unit)} error {_mm(p.err, p.unit)}" for p in step.parts
        )
        lines.append(
            f"step {_value(step.seq):<7} {step.status:<9} {parts}  rtt {_mm(step.rtt_ms, 'ms', 1)}"
        )
    if status.fault_detail:
        lines += [
            f"FAULT        {status.fault_detail}",
            "             fix the cause, then press and release the remote switch",
        ]
    return lines


def _limits(values: Any, unit: str) -> str:
    """`[min, max, max step, max speed]` as the master heard them from the slave."""
    if not isinstance(values, list) or len(values) != 4:
        return "unknown"
    lo, hi, step, speed = values
    return f"[{lo:g}, {hi:g}] {unit}, steps ≤ {step:g} {unit} at ≤ {speed:g} {unit}/s"


def _reset(args: argparse.Namespace) -> int:
    ack = _call(args, Reset(), ResetAck)
    if ack is None:
        return 1
    assert isinstance(ack, ResetAck)
    if not emit_json(args, ack.model_dump(mode="json"), "rcs reset"):
        print(("reset: " if ack.ok else "reset refused: ") + ack.detail)
    return 0 if ack.ok else 1


def _stop(args: argparse.Namespace) -> int:
    if _call(args, Stop(reason=args.reason), None) is None:
        return 1
    if not emit_json(args, {"stop_sent": True, "reason": args.reason}, "rcs stop"):
        print("stop sent: the slave halts every axis (rcs status shows the result)")
    return 0
