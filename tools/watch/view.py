"""What `rcs watch` draws: one frame from the last Status of each daemon (or why it is
unreachable), as rich tables. Pure: data in, a renderable out, so `--once` and the live view
draw the same thing."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from rich.console import Group, RenderableType
from rich.table import Table
from rich.text import Text

from protocol.messages import Status
from tools.watch.compensation import axis_compensation
from tools.watch.steps import Part, StepView, step_views


@dataclass
class Seen:
    """The last answer from one daemon, or why there is none."""

    where: str
    status: Status | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    error: str = ""  # non-empty: unreachable now
    at_s: float = 0.0  # time.monotonic() of the last answer
    polls: int = 0

    def update(self, status: Status) -> None:
        self.status = status
        self.extra = json.loads(status.extra_json or "{}")
        self.error = ""
        self.at_s = time.monotonic()
        self.polls += 1

    def fail(self, error: str) -> None:
        self.error = error


def _f(value: Any, unit: str = "", digits: int = 3) -> str:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return "-"
    return f"{value:.{digits}f}{' ' + unit if unit else ''}"


def _yes(flag: Any) -> str:
    return "-" if flag is None else ("yes" if flag else "no")


def _lost(values: Any) -> str:
    if not isinstance(values, dict) or not values:
        return "none"
    return ", ".join(f"{k} {_f(v)}" for k, v in values.items())


def _unreachable(name: str, seen: Seen) -> Text:
    if not seen.error:  # no answer yet, no failure yet
        return Text(f"{name}: connecting to {seen.where} ...", style="yellow")
    age = f", last answer {time.monotonic() - seen.at_s:.0f} s ago" if seen.polls else ""
    return Text(f"{name} UNREACHABLE: {seen.error} (retrying{age})", style="bold red")


def positions(slave: Seen, master: Seen) -> Table:
    table = Table(title="positions", title_justify="left", expand=False)
    for col in ("", "translation", "rotation"):
        table.add_column(col, justify="right" if col else "left")
    m, s = master.status, slave.status
    if m is not None and not master.error:
        table.add_row("master hand", _f(m.translation_mm, "mm", 4), _f(m.rotation_deg, "deg"))
    else:
        table.add_row("master hand", "unreachable" if master.error else "...", "")
    if s is not None and not slave.error:
        table.add_row("slave", _f(s.translation_mm, "mm", 4), _f(s.rotation_deg, "deg"))
        motion = slave.extra.get("motion") or {}
        table.add_row(
            "following error",
            _f(motion.get("following_error_mm"), "mm", 4),
            _f(motion.get("following_error_deg"), "deg"),
        )
    else:
        table.add_row("slave", "unreachable" if slave.error else "...", "")
    if m is not None and s is not None and not (master.error or slave.error):
        table.add_row(
            "hand − slave",
            _f(m.translation_mm - s.translation_mm, "mm", 4),
            _f(m.rotation_deg - s.rotation_deg, "deg"),
        )
    return table


def slave_panel(seen: Seen) -> RenderableType:
    s = seen.status
    if s is None or seen.error:
        return _unreachable("slave", seen)
    table = Table(title=f"slave {seen.where}", title_justify="left", show_header=False)
    table.add_column("what")
    table.add_column("value")
    state_style = "bold red" if s.state == "fault" else "green"
    table.add_row(
        "state",
        Text(f"{s.state}   master connected: {_yes(s.master_connected)}", style=state_style),
    )
    clamp = "closed" if s.clamp_closed else "OPEN"
    force = "no data" if s.force_n is None else f"{s.force_n:.3f} N"
    table.add_row("clamp / force", f"{clamp}   force {force}")
    combined = (seen.extra.get("motion") or {}).get("combined_done", "-")
    table.add_row(
        "steps",
        f"done {s.steps_done} ({combined} combined)  rejected {s.steps_rejected}  fault "
        f"{s.steps_fault}  replayed {s.steps_replayed}",
    )
    link = seen.extra.get("link") or {}
    table.add_row(
        "link",
        f"frames rejected {s.frames_rejected}  deadman trips "
        f"{s.deadman_trips}  monitors throttled "
        f"{link.get('status_throttled', '-')}",
    )
    axes = axis_compensation(seen.extra, s.model_id)
    table.add_row("model", "   ".join(f"{a.axis} {a.active or '(none)'}" for a in axes))
    if s.state == "fault":
        table.add_row(
            Text("FAULT", style="bold red"),
            Text(f"{s.fault_reason.name} alarm {s.alarm_code:#x}: {s.fault_detail}", style="red"),
        )
        table.add_row("hint", "check the robot, then: rcs reset")
    for a in axes:
        if a.no_fit():
            table.add_row(Text("WARNING", style="yellow"), Text(a.no_fit(), style="yellow"))
    return table


def master_panel(seen: Seen) -> RenderableType:
    m = seen.status
    if m is None or seen.error:
        return _unreachable("master", seen)
    ex = seen.extra
    handle, knob = ex.get("handle") or {}, ex.get("knob") or {}
    teleop, link = ex.get("teleop") or {}, ex.get("link") or {}
    table = Table(title=f"master {seen.where}", title_justify="left", show_header=False)
    table.add_column("what")
    table.add_column("value")
    style = "bold red" if m.state == "fault" else ("green" if m.master_connected else "yellow")
    table.add_row(
        "state",
        Text(
            f"{m.state}   link to slave: "
            f"{'up' if m.master_connected else 'DOWN'} "
            f"({link.get('slave', '?')})",
            style=style,
        ),
    )
    table.add_row(
        "link",
        f"session {link.get('session', '-')}  heartbeat rtt "
        f"{_f(link.get('heartbeat_rtt_ms'), 'ms', 2)}  outages "
        f"{link.get('outages', '-')}  reconnects {link.get('reconnects', '-')}",
    )
    table.add_row(
        "timing",
        f"step round trip {_f(teleop.get('rtt_ms'), 'ms', 1)} (mean "
        f"{_f(teleop.get('rtt_mean_ms'), 'ms', 1)})  tracking lag "
        f"{_f(teleop.get('lag_ms'), 'ms', 1)}",
    )
    table.add_row(
        "clutch", "engaged (motion not sent)" if knob.get("clutch_engaged") else "released"
    )
    lever = handle.get("lever")
    lever_text = f"   lever {lever} {_f(handle.get('lever_v'), 'V', 2)}" if lever else ""
    table.add_row("clamp", f"{'closed' if m.clamp_closed else 'OPEN'}{lever_text}")
    battery = handle.get("battery_v")
    if battery is not None:
        table.add_row("battery", f"{_f(battery, 'V', 2)} {handle.get('battery', '')}")
    force = "no data" if m.force_n is None else f"{m.force_n:.3f} N"
    dac = handle.get("force_dac")
    table.add_row("force shown", force + (f"   indicator {dac}/255" if dac is not None else ""))
    if "translation_counts" in handle:
        table.add_row(
            "encoders",
            f"translation {handle['translation_counts']}  rotation "
            f"{handle.get('rotation_counts')} counts  errors "
            f"{handle.get('encoder_errors', 0)}",
        )
    table.add_row(
        "steps",
        f"sent {teleop.get('steps_sent', '-')} ({teleop.get('combined_sent', 0)} combined)  "
        f"done {m.steps_done}  "
        f"rejected {m.steps_rejected}  fault {m.steps_fault}",
    )
    table.add_row(
        "lost travel", f"{_lost(teleop.get('lost_mm'))} mm; {_lost(teleop.get('lost_deg'))} deg"
    )
    if m.fault_detail:
        table.add_row(Text("FAULT", style="bold red"), Text(m.fault_detail, style="red"))
        table.add_row("hint", "fix the cause, then press and release the remote switch")
    elif not m.master_connected:
        table.add_row(
            "hint",
            "the master is not connected: is the slave daemon running, is "
            "the link (cable, [link] host/port) right?",
        )
    return table


def _parts(step: StepView, value: Callable[[Part], Any], digits: int = 3) -> str:
    """One cell of a step: each part's value in its unit, a line each (a combined step's two)."""
    return "\n".join(_f(value(p), p.unit, digits) for p in step.parts)


def steps_table(master: Seen, steps_n: int = 6) -> Table:
    table = Table(
        title="last steps (both axes; error = slave displacement − command)",
        title_justify="left",
    )
    for col in ("seq", "status", "axis", "cmd", "slave", "error", "round trip", "lag"):
        table.add_column(col, justify="left" if col in ("status", "axis") else "right")
    rows = (master.extra.get("steps") or []) if not master.error else []
    steps = step_views(rows)
    for step in steps[-steps_n:]:
        table.add_row(
            str(step.seq if step.seq is not None else "-"),
            step.status,
            "\n".join(p.axis for p in step.parts) if step.combined else step.axis,
            _parts(step, lambda p: p.cmd),
            _parts(step, lambda p: p.slave),
            _parts(step, lambda p: p.err, 4),
            _f(step.rtt_ms, "ms", 1),
            _f(step.lag_ms, "ms", 0),
            style=None if step.done else "red",
        )
    if not steps:
        table.add_row("-", "no steps yet" if not master.error else "master unreachable", *[""] * 6)
    return table


def frame(slave: Seen, master: Seen, interval_s: float, live: bool) -> RenderableType:
    keys = "   q: quit" if live else ""
    head = Text(
        f"rcs watch   slave {slave.where}   master {master.where}   every {interval_s:g} s{keys}",
        style="bold",
    )
    return Group(
        head,
        positions(slave, master),
        slave_panel(slave),
        master_panel(master),
        steps_table(master),
    )
