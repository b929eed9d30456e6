"""The slave's composition root: configuration → drives, compensator, clamp, executor, server.
The only place that knows which backend implements which boundary."""

from __future__ import annotations

import asyncio
import gc

import structlog

from firmware_shims.daemon.clock import make_clock
from firmware_shims.daemon.systemd import notify, watchdog_loop
from firmware_shims.daemon.tasks import stop_on_signals
from firmware_shims.daemon.tls import require_tls_off_loopback, server_ssl_context
from firmware_shims.drive import DriveFault
from firmware_shims.registry import CLAMP, DRIVE, FORCE, POSITION_SENSOR, Kind, backends_of
from protocol.messages import Axis
from slave_daemon.compensation import build_compensator
from slave_daemon.compensation.admin import ModelAdmin
from slave_daemon.config import SlaveConfig
from slave_daemon.executor import AxisRunner, StepExecutor
from slave_daemon.server import SlaveServer

log = structlog.get_logger("slave")


def simulated_boundaries(config: SlaveConfig) -> list[str]:
    """Every boundary this configuration simulates, as "name (backend)"."""
    return [f"{c.section} ({c.backend})" for c in backends_of(config) if c.simulated]


class SlaveApp:
    """Everything the slave runs, built from one validated configuration."""

    def __init__(self, config: SlaveConfig) -> None:
        self.config = config
        self.clock = make_clock(config.time_scale)
        drives = DRIVE.build(config.drive, self.clock)
        sensors = POSITION_SENSOR.build(config.position_sensor, self.clock)(drives)
        t, r = config.translation, config.rotation
        axes = {
            Axis.TRANSLATION: AxisRunner(
                drives[Axis.TRANSLATION],
                t.limits(),
                build_compensator(config.compensation),
                sensors[Axis.TRANSLATION],
            ),
            Axis.ROTATION: AxisRunner(
                drives[Axis.ROTATION],
                r.limits(),
                build_compensator(config.compensation, Axis.ROTATION),  # identity by default
                sensors[Axis.ROTATION],
            ),
        }
        self.clamp = CLAMP.build(config.clamp, self.clock)
        self.force = FORCE.build(config.force, self.clock)
        self.executor = StepExecutor(axes, self.clamp, force=self.force.reading)
        # the model store, activation without a restart, and the compensation watch
        self.models = ModelAdmin(config.compensation, axes)
        link = config.link
        require_tls_off_loopback(link.host, link.tls, link.plaintext)
        self.server = SlaveServer(
            self.executor,
            host=link.host,
            port=link.port,
            link_timeout_s=link.link_timeout_s,
            ssl_context=server_ssl_context(link.tls) if link.tls else None,
            peer_name=link.tls.peer_name if link.tls else None,
            max_monitors=config.max_monitors,
            extra_status=lambda: {
                "force": self.force.stats(),
                "clamp": self.clamp.status(),
                "compensation": self.models.status(),
            },
            handshake_timeout_s=link.handshake_timeout_s,
            max_pending=link.max_pending,
            status_rate_hz=link.status_rate_hz,
            status_burst=link.status_burst,
            monitor_idle_s=link.monitor_idle_s,
            admin_socket=link.admin_socket,
            admin_socket_mode=link.admin_socket_mode,
            models=self.models,
            max_window=link.max_window,
        )

    async def start(self) -> int:
        simulated = simulated_boundaries(self.config)
        if simulated:
            log.warning(
                "simulated_boundaries",
                simulated=simulated,
                hint="set the real backends in /etc/rcs/slave.toml (see "
                "systemd/slave.example.toml); rcs config show lists them",
            )
        if DRIVE.kind(self.config.drive.backend) is not Kind.REAL:
            real = " or ".join(f'"{n}"' for n in DRIVE.names(Kind.REAL))
            log.warning(
                "simulated_drive",
                backend=self.config.drive.backend,
                hint=f"set [drive] backend = {real} to drive the real motors",
            )
        await self.server.bind()  # a port in use fails here, before any hardware is opened
        try:
            await self.force.start()
            await self.clamp.open()
            await self.executor.start()
        except BaseException as exc:
            await self.clamp.close()
            await self.force.close()
            await self.server.close()
            if isinstance(exc, DriveFault):  # a start-up error: one line with its hint
                hint = f" (hint: {exc.hint})" if exc.hint else ""
                raise OSError(f"drive: {exc.detail}{hint}") from exc
            raise
        return await self.server.start()

    async def close(self) -> None:
        await self.server.close()
        await self.executor.close()
        await self.clamp.close()
        await self.force.close()

    async def run(self, ready_file: str | None = None) -> int:
        port = await self.start()
        gc.collect()  # then what start-up left alive out of the collector's walks: a full
        gc.freeze()  # collection later costs µs, not the ~70 ms of 55k objects, mid-step
        if ready_file:
            # loopback and tests learn the ephemeral port from this file (written atomically)
            import os

            tmp = f"{ready_file}.tmp"
            with open(tmp, "w", encoding="utf-8") as f:
                f.write(f"{port}\n")
            os.replace(tmp, ready_file)
        notify(f"READY=1\nSTATUS=listening on {self.config.link.host}:{port}")
        stop = stop_on_signals()
        watchdog = asyncio.create_task(watchdog_loop())
        await stop.wait()
        log.info("shutting_down")
        notify("STOPPING=1")
        watchdog.cancel()
        await self.close()
        return 0
