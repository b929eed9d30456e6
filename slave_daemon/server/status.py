"""What the slave reports: `Status` for monitors (`rcs status`, `rcs watch`), with the link's
counters, each drive's report and each axis's following error packed into its `extra_json`,
and the `HelloAck` a peer gets at admission (positions, limits, the link timeout — the one
deadman both ends use)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from firmware_shims.daemon.endpoints import fit_json
from protocol.messages import (
    MAX_ABS_DELTA_MU,
    MAX_ABS_POSITION_MU,
    MAX_ABS_VELOCITY_MU_S,
    AckReason,
    Axis,
    HelloAck,
    Status,
)
from protocol.session import StepLedger
from slave_daemon.executor import AxisLimits, StepExecutor

#: one Status serves every monitor for this long (it is cheap, not free)
STATUS_CACHE_S = 0.005


@dataclass
class LinkStats:
    connections: int = 0
    refused_busy: int = 0
    frames_rejected: int = 0
    steps_replayed: int = 0
    steps_queued: int = 0  # look-ahead steps held behind a running one
    queued_dropped: int = 0  # ... dropped unstarted (master silent, gone or halted)
    deadman_trips: int = 0
    silent_masters_closed: int = 0
    handshake_timeouts: int = 0
    pending_evicted: int = 0
    unauthorised: int = 0
    status_throttled: int = 0
    floods_cut: int = 0
    overflow_admitted: int = 0  # admin / local connections past their slots (Stop, Status)
    idle_closed: int = 0
    hellos_held: int = 0  # new master sessions held while the previous one could resume
    actions_abandoned: int = 0  # started, then failed unexecuted (their batch broke the rules)
    watchdog_failed: int = 0  # running actions the watchdog failed (orphaned or hung)
    last_error: str = ""
    reasons: dict[str, int] = field(default_factory=dict)


class StatusReport:
    """Builds the slave's `Status` and `HelloAck` from the executor, the ledger and the link's
    counters; `cached` shares one `Status` between monitors asking at once."""

    def __init__(
        self,
        executor: StepExecutor,
        ledger: StepLedger,
        stats: LinkStats,
        extra: Callable[[], dict[str, Any]],
        started_s: float,
    ) -> None:
        self.executor = executor
        self.ledger = ledger
        self.stats = stats
        self.extra = extra  # more sections (the force sensor's)
        self.started_s = started_s
        self._cache: tuple[float, Status] | None = None

    def cached(self, now: float, *, master_connected: bool) -> Status:
        cached = self._cache
        if cached is None or now - cached[0] > STATUS_CACHE_S:
            cached = (now, self.status(now, master_connected=master_connected))
            self._cache = cached
        return cached[1]

    def status(self, now: float, *, master_connected: bool) -> Status:
        ex = self.executor
        tr = ex.axes[Axis.TRANSLATION]
        rot = ex.axes.get(Axis.ROTATION)
        force_n, age_ms = ex.force()
        extra = {
            "link": {
                **vars(self.stats),
                "queued_seq": self.ledger.queued[0] if self.ledger.queued else None,
            },
            "drives": {a.name.lower(): _rounded(r.drive.status()) for a, r in ex.axes.items()},
            "motion": _motion(ex),
            **self.extra(),
        }
        return Status(
            translation_mm=tr.position_mu,
            rotation_deg=rot.position_mu if rot else 0.0,
            fault_reason=ex.fault.reason if ex.fault else AckReason.NONE,
            alarm_code=ex.fault.alarm_code if ex.fault else 0,
            clamp_closed=ex.clamp.closed,
            master_connected=master_connected,
            steps_done=ex.steps_done,
            steps_rejected=ex.steps_rejected,
            steps_fault=ex.steps_fault,
            steps_replayed=self.stats.steps_replayed,
            frames_rejected=self.stats.frames_rejected,
            deadman_trips=self.stats.deadman_trips,
            uptime_s=now - self.started_s,
            force_n=force_n,
            force_age_ms=age_ms,
            state="fault" if ex.fault else ("busy" if self.ledger.running else "ready"),
            model_id=ex.model_id,
            fault_detail=(f"{ex.fault.detail} {ex.fault.hint}".strip() if ex.fault else "")[:500],
            extra_json=fit_json(extra),
        )

    def hello_ack(self, link_timeout_s: float, resumed: bool, window: int = 1) -> HelloAck:
        tr = self.executor.axes[Axis.TRANSLATION]
        rot = self.executor.axes.get(Axis.ROTATION)
        return HelloAck(
            resumed=resumed,
            last_executed_seq=self.ledger.last_executed_seq,
            translation_mm=tr.position_mu,
            translation_target_mm=tr.target_mu,
            rotation_deg=rot.position_mu if rot else 0.0,
            rotation_target_deg=rot.target_mu if rot else 0.0,
            translation_min_mm=tr.limits.min_mu,
            translation_max_mm=tr.limits.max_mu,
            max_step_mm=tr.limits.max_step_mu,
            max_speed_mm_s=tr.limits.max_speed_mu_s,
            link_timeout_ms=max(1, round(link_timeout_s * 1e3)),
            clamp_closed=self.executor.clamp.closed,
            fault=self.executor.fault is not None,
            model_id=self.executor.model_id,
            window=window,
            **(rotation_limit_fields(rot.limits) if rot else {}),
        )


def rotation_limit_fields(lim: AxisLimits) -> dict[str, float]:
    """The rotation's limits as the HelloAck's tail fields, within the wire's bounds (a step or
    speed past those could not be sent anyway)."""

    def bounded(value: float, bound: float) -> float:
        return max(-bound, min(bound, value))

    return {
        "rotation_min_deg": bounded(lim.min_mu, MAX_ABS_POSITION_MU),
        "rotation_max_deg": bounded(lim.max_mu, MAX_ABS_POSITION_MU),
        "max_step_deg": bounded(lim.max_step_mu, MAX_ABS_DELTA_MU),
        "max_speed_deg_s": bounded(lim.max_speed_mu_s, MAX_ABS_VELOCITY_MU_S),
    }


def _motion(ex: StepExecutor) -> dict[str, Any]:
    """Each axis's following error (measured − the slave's commanded position; None before the
    first measurement) and the combined steps done: what `rcs watch` shows per axis. Compact:
    the Status frame's extra is bounded."""
    out: dict[str, Any] = {}
    for axis, unit in ((Axis.TRANSLATION, "mm"), (Axis.ROTATION, "deg")):
        runner = ex.axes.get(axis)
        if runner is not None:
            error = runner.position_mu - runner.target_mu
            out[f"following_error_{unit}"] = round(error, 4) if math.isfinite(error) else None
    out["combined_done"] = ex.combined_done
    return out


def _rounded(value: Any) -> Any:
    """A drive's report with its floats to 4 decimals (the frame's room is for the sections)."""
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return round(value, 4) if isinstance(value, float) else value
