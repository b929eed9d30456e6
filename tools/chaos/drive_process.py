"""`python -m tools.chaos.drive_process`: the register-level simulated AZD-KD (ids 1, 2) on a
pty, in a process of its own, as a real drive is — it keeps its position when the slave is
killed. On SIGTERM it writes what it did (moves triggered, carriage position) as JSON, the
witness the chaos scenarios trust rather than the slave's own counters."""

from __future__ import annotations

import argparse
import asyncio
import json
from pathlib import Path

from firmware_shims.daemon.clock import make_clock
from firmware_shims.daemon.logs import configure_logging
from firmware_shims.daemon.tasks import stop_on_signals
from firmware_shims.drive.azd_kd.config import AzdKdSimConfig
from firmware_shims.drive.azd_kd.sim import SimLine, sim_axes


async def serve(args: argparse.Namespace) -> None:
    cfg = AzdKdSimConfig(sigma_mm=args.sigma_mm)
    line = SimLine(sim_axes(cfg), make_clock(args.time_scale), links=(args.link, None))
    await line.open()
    stop = stop_on_signals()
    await stop.wait()
    server = line.server
    drivers = {}
    if server is not None:
        for device_id in (1, 2):
            d = server.driver(device_id)
            d.update(d.clock.now())
            drivers[str(device_id)] = {
                "moves": d.moves_n,
                "carriage_mu": d.carriage_mu,
                "command_steps": d.command_steps,
            }
    Path(args.stats).write_text(json.dumps({"drivers": drivers}))
    await line.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--link", required=True)
    parser.add_argument("--stats", required=True)
    parser.add_argument("--sigma-mm", type=float, default=0.0)
    parser.add_argument("--time-scale", type=float, default=1.0)
    args = parser.parse_args()
    configure_logging("json", "warning")
    asyncio.run(serve(args))


if __name__ == "__main__":
    main()
