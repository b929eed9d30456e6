"""What the master reports to monitors (`rcs status --master`, `rcs watch`): the handle, the
teleoperation and the link, built from in-memory state only (no I/O), so that answering a monitor
never slows the sampling. `status_server.py` serves it."""

from __future__ import annotations

import math
import os
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from firmware_shims.daemon.endpoints import fit_json
from master_daemon.link import SlaveLink
from master_daemon.teleop import Teleoperation
from protocol.messages import MAX_ABS_POSITION_MU, AckReason, Axis, HelloAck, Status
from protocol.steplog import AXIS_UNITS, TRANSLATION, StepLogWriter

#: step rows kept for monitors, one per axis a step moved (a combined step is two): the last
#: few steps are shown; the frame's room trims the oldest rows (`fit_json`)
RECENT_STEPS = 12


def _num(value: Any, digits: int = 4) -> Any:
    """JSON-safe and short: floats rounded, NaN/inf as null."""
    if isinstance(value, float):
        return round(value, digits) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _num(v, digits) for k, v in value.items()}
    if isinstance(value, list):
        return [_num(v, digits) for v in value]
    return value


class StatusRecorder(StepLogWriter):
    """The teleoperation's step log as seen by monitors: the last rows in memory (the step
    errors, round trips and tracking lag `rcs watch` shows), passed on to the configured CSV
    writer when there is one."""

    def __init__(self, inner: StepLogWriter | None, keep: int = RECENT_STEPS) -> None:
        # no file of its own: StepLogWriter.__init__ is not called
        self.inner = inner
        self.path = inner.path if inner is not None else Path(os.devnull)
        self.recent: deque[dict[str, Any]] = deque(maxlen=keep)
        self.rows = 0
        self.last_force_n: float | None = None
        self.last_rtt_ms: float | None = None
        self.last_lag_ms: float | None = None

    def write(self, row: dict[str, Any]) -> None:
        if self.inner is not None:
            self.inner.write(row)
        self.rows += 1
        before, after, cmd = row.get("slave_before_mm"), row.get("slave_after_mm"), row["cmd_mm"]
        error = None
        if row["status"] == "DONE" and before is not None and after is not None:
            error = after - before - cmd
        if row.get("force_n") is not None:
            self.last_force_n = row["force_n"]
        if row.get("rtt_ms") is not None:
            self.last_rtt_ms = row["rtt_ms"]
        if row.get("lag_ms") is not None:
            self.last_lag_ms = row["lag_ms"]
        axis = row.get("axis") or TRANSLATION
        recent = {
            "seq": row.get("seq"),
            # which axis, in which unit: the value columns hold it (as the step log's do)
            "axis": axis,
            "unit": row.get("unit") or AXIS_UNITS.get(axis, "mm"),
            "combined": 1 if row.get("combined") else None,  # both axes at once: two rows
            "status": row["status"],
            "reason": None if row.get("reason") in ("", "NONE") else row.get("reason"),
            "cmd_mm": cmd,
            "slave_mm": after,
            "err_mm": error,  # slave displacement − command (the loopback's convention)
            "rtt_ms": _ms(row.get("rtt_ms")),
            "lag_ms": _ms(row.get("lag_ms")),
        }
        # compact: the frame's room holds a few steps of both axes (what is absent is None)
        self.recent.append({k: v for k, v in recent.items() if v is not None})

    def close(self) -> None:
        if self.inner is not None:
            self.inner.close()


class MasterStatus:
    """Builds the master's `Status` (and the HelloAck a monitor gets) from in-memory state."""

    def __init__(
        self,
        link: SlaveLink,
        teleop: Teleoperation,
        recorder: StatusRecorder,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.link = link
        self.teleop = teleop
        self.recorder = recorder
        self._clock = clock
        self._started = clock()

    def _handle(self) -> dict[str, Any]:
        """The handle's own counters (encoder counts, clutch, ADC channels): hardware and
        sim_hardware backends; a scripted source has none."""
        motion = self.teleop.motion
        report = getattr(motion, "status", None)
        out: dict[str, Any] = dict(report()) if callable(report) else {"backend": "scripted"}
        analog = getattr(motion, "analog", None)
        if analog is not None:
            cfg, st = analog.config, analog.state
            volts_per_code = cfg.vref_v / 256
            out["lever_v"] = st.codes[cfg.clamp_channel] * volts_per_code
            out["lever"] = {True: "closed", False: "open", None: "unknown"}[st.clamp_closed]
            force = self.recorder.last_force_n
            if force is not None and math.isfinite(force):  # what the indicator shows
                out["force_dac"] = min(255, round(abs(force) / cfg.force_full_scale_n * 255))
        return out

    def status(self) -> Status:
        teleop, link = self.teleop, self.link
        sample = teleop.last_sample
        tr, rot = teleop.segmenters[Axis.TRANSLATION], teleop.segmenters[Axis.ROTATION]
        linked = link.status()
        handle = self._handle()
        fault = sample.fault if sample is not None else ""
        stats = teleop.stats
        rtts = stats.rtt_ms[-50:]
        extra = {
            "handle": _num(handle, 3),
            "knob": {
                "translation_mm": sample.translation_mm if sample else None,
                "rotation_deg": sample.rotation_deg if sample else None,
                "clutch_engaged": sample.clutch_engaged if sample else None,
                "slave_mm": teleop.slave_mm,
            },
            "teleop": {
                "steps_sent": stats.steps_sent,
                "combined_sent": stats.combined_sent,  # both axes at once
                "pending_mm": tr.pending_mu,
                "in_flight_mm": tr.frame.in_flight_mu,  # sent, not yet acknowledged
                "rtt_ms": self.recorder.last_rtt_ms,
                "rtt_mean_ms": sum(rtts) / len(rtts) if rtts else None,
                "lag_ms": self.recorder.last_lag_ms,
                "outages": stats.link_outages,
                "last_fault": stats.last_fault,
                **{k: v for k, v in teleop.status().items() if k.startswith("lost_")},
            },
            "link": {k: v for k, v in linked.items() if k != "session_id"}
            | {
                "session": f"{linked['session_id']:#010x}",
                "slave": f"{link.config.host}:{link.config.port}",
            },
            "steps": list(self.recorder.recent),
        }
        state = "fault" if fault else ("connected" if linked["connected"] else "connecting")
        return Status(
            translation_mm=_clip(tr.hand_mu()),
            rotation_deg=_clip(rot.hand_mu()),
            fault_reason=AckReason.NONE,
            clamp_closed=sample.clamp_closed if sample is not None else True,
            master_connected=bool(linked["connected"]),  # here: connected to the slave
            steps_done=stats.steps_done,
            steps_rejected=stats.steps_rejected,
            steps_fault=stats.steps_fault,
            steps_replayed=int(linked["replays"]),
            frames_rejected=sum(int(v) for v in linked["errors"].values()),
            uptime_s=max(0.0, self._clock() - self._started),
            force_n=_force(self.recorder.last_force_n),
            state=state,
            model_id=(link.hello_ack.model_id if link.hello_ack is not None else "")[:500],
            fault_detail=fault[:500],
            extra_json=fit_json(_num(extra), trim="steps"),
        )

    def hello_ack(self) -> HelloAck:
        """What a monitor learns first: where the hand is, and the slave's limits as the master
        last heard them (wide bounds before the first session)."""
        st = self.status()
        slave = self.link.hello_ack
        return HelloAck(
            resumed=False,
            last_executed_seq=self.link.session.last_acked_seq,
            translation_mm=st.translation_mm,
            translation_target_mm=st.translation_mm,
            rotation_deg=st.rotation_deg,
            rotation_target_deg=st.rotation_deg,
            translation_min_mm=slave.translation_min_mm if slave else -MAX_ABS_POSITION_MU,
            translation_max_mm=slave.translation_max_mm if slave else MAX_ABS_POSITION_MU,
            max_step_mm=slave.max_step_mm if slave else 1.0,
            max_speed_mm_s=slave.max_speed_mm_s if slave else 1.0,
            rotation_min_deg=slave.rotation_min_deg if slave else None,
            rotation_max_deg=slave.rotation_max_deg if slave else None,
            max_step_deg=slave.max_step_deg if slave else None,
            max_speed_deg_s=slave.max_speed_deg_s if slave else None,
            link_timeout_ms=max(1, round(self.link.config.link_timeout_s * 1e3)),
            clamp_closed=st.clamp_closed,
            fault=st.state == "fault",
            model_id=st.model_id,
        )


def _ms(value: Any) -> Any:
    """A time for a monitor, to 0.1 ms."""
    return round(value, 1) if isinstance(value, float) and math.isfinite(value) else value


def _clip(value_mu: float) -> float:
    if not math.isfinite(value_mu):
        return 0.0
    return max(-MAX_ABS_POSITION_MU, min(MAX_ABS_POSITION_MU, value_mu))


def _force(force_n: float | None) -> float | None:
    if force_n is None or not math.isfinite(force_n):
        return None
    return max(-1000.0, min(1000.0, force_n))
