"""The master's composition root: configuration → motion source, step log, link to the slave,
teleoperation. The only place that knows which backend implements which boundary."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
from typing import Any

import structlog

from firmware_shims.daemon.clock import Clock, make_clock
from firmware_shims.daemon.systemd import notify, watchdog_loop
from firmware_shims.daemon.tls import (
    client_ssl_context,
    require_tls_off_loopback,
    server_ssl_context,
)
from firmware_shims.motion import MotionSource
from firmware_shims.registry import MOTION
from master_daemon.config import MasterConfig
from master_daemon.link import SlaveLink
from master_daemon.status_report import MasterStatus, StatusRecorder
from master_daemon.status_server import StatusServer
from master_daemon.teleop import Teleoperation
from protocol.steplog import StepLogWriter

log = structlog.get_logger("master")


class MasterApp:
    """Everything the master runs: the link (connect, handshake, heartbeats, reconnect) serving
    the teleoperation (sampling, steps, step log)."""

    def __init__(self, link: SlaveLink, teleop: Teleoperation, recorder: StatusRecorder) -> None:
        self.link = link
        self.teleop = teleop
        self.monitored = MasterStatus(link, teleop, recorder)  # what the status endpoint shows
        self.failure: str | None = None  # why `run` returned non-zero, in one line

    async def run(self) -> int:
        """Run until the scripted motion is played and acknowledged (exit_when_done) or until
        cancelled. Returns the process exit code; `failure` says why when it is not 0."""
        try:
            code = await self.link.run(self.teleop)
            if code != 0:
                self.teleop.end_outage("GAVE_UP")
                self.failure = self.link.failure
            elif self.teleop.done:
                code, why = self.teleop.outcome()
                self.failure = why or None
            if self.failure:
                log.error("run_failed", why=self.failure, **self.status())
            return code
        finally:
            await self.teleop.close()

    def status(self) -> dict[str, Any]:
        return {"link": self.link.status(), "teleop": self.teleop.status()}


def build_master(
    config: MasterConfig,
    *,
    motion: MotionSource | None = None,
    clock: Clock | None = None,
    step_log: StepLogWriter | None = None,
    session_id: int | None = None,
) -> MasterApp:
    """The configured master; tests may bring their own motion source (with its clock) and
    step log."""
    link = config.link
    require_tls_off_loopback(link.host, link.tls, link.plaintext)
    clock = clock if clock is not None else make_clock(config.time_scale)
    if motion is None:
        motion = MOTION.build(config.motion, clock)
    if step_log is None and config.step_log:
        step_log = StepLogWriter(config.step_log)
    recorder = StatusRecorder(step_log)  # the last steps, for monitors; writes on to the log
    return MasterApp(
        SlaveLink(
            link,
            config.reconnect,
            session_id=session_id,
            ssl_context=client_ssl_context(link.tls) if link.tls else None,
            server_hostname=link.tls.peer_name if link.tls else None,
        ),
        Teleoperation(config, motion, clock, step_log=recorder),
        recorder,
    )


def build_status_server(config: MasterConfig, app: MasterApp) -> StatusServer | None:
    """The status endpoint (`[status]`), authorised as the slave's link is: TLS when
    configured, plaintext only in loopback mode on a loopback address."""
    status, link = config.status, config.link
    if not status.enabled:
        return None
    if status.port is not None:
        require_tls_off_loopback(status.host, link.tls, link.plaintext)
    ctx = server_ssl_context(link.tls) if link.tls and status.port is not None else None
    return StatusServer(status, app.monitored, ssl_context=ctx)


async def run_master(config: MasterConfig) -> int:
    app = build_master(config)
    status_server = build_status_server(config, app)
    if status_server is not None:
        await status_server.start()
    notify("READY=1\nSTATUS=connecting to the slave")
    main = asyncio.create_task(app.run())
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, main.cancel)
    watchdog = asyncio.create_task(watchdog_loop())
    try:
        code = await main
    except asyncio.CancelledError:
        log.info("shutting_down")
        notify("STOPPING=1")
        return 0
    finally:
        watchdog.cancel()
        if status_server is not None:
            await status_server.close()
    if code != 0 and app.failure:
        print(f"rcs-master: {app.failure}", file=sys.stderr)
    return code
