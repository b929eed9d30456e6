"""Master daemon CPU use while it samples both encoder axes at 1 kHz through the `sim_hardware`
backend (the real handle code over the simulated LS7366R/PCF8591/switch) and streams steps to a
real slave process: CPU time of the master process over its wall time (from wait4's rusage).
The simulated chips run inside the master process, so this overstates the Pi's cost."""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from tools.bench import BenchResult
from tools.loopback import LoopbackRun, master_overrides, slave_overrides
from tools.procs import start_master, start_slave, stopping

NAME = "master-cpu"
DESCRIPTION = "master daemon CPU share sampling both axes at 1 kHz (sim_hardware backend)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="sampling rate")
    parser.add_argument(
        "--encoder", choices=["ls7366r", "gpiod"], default="ls7366r", help="encoder backend"
    )
    parser.add_argument("--targets-mm", default="30,45", help="operator targets (there and back)")
    parser.add_argument("--seed", type=int, default=0, help="random seed")


def _read_cost_us(encoder: str, n: int = 20_000) -> float:
    """In-process cost of one `Handle.read()` (both axes, clutch, ADC snapshot), sim chips
    included, on a manual clock."""
    import asyncio

    from firmware_shims.daemon.clock import Clock
    from firmware_shims.motion.config import SimHardwareMotionConfig
    from firmware_shims.motion.sim_hardware import build_sim_handle

    class Manual(Clock):
        t = 0.0

        def now(self) -> float:
            return self.t

    clock = Manual()
    handle, _ = build_sim_handle(
        SimHardwareMotionConfig(backend="sim_hardware", encoder=encoder), clock
    )

    async def main() -> float:
        await handle.open()
        t0 = time.perf_counter()
        for _ in range(n):
            clock.t += 0.001
            await handle.read()
        dt = time.perf_counter() - t0
        await handle.close()
        return dt / n * 1e6

    return asyncio.run(main())


def run(args: argparse.Namespace) -> BenchResult:
    spec = LoopbackRun(profile="operator", time_scale=1.0, seed=args.seed)
    targets = ", ".join(str(float(x)) for x in args.targets_mm.split(","))
    extra = [
        'motion.backend="sim_hardware"',
        f'motion.encoder="{args.encoder}"',
        f"motion.targets_mm=[{targets}]",
        f"sample_rate_hz={args.rate_hz}",
        'log_level="info"',
        'log_format="json"',
    ]
    with tempfile.TemporaryDirectory(prefix="rcs-bench-cpu-") as tmp:
        slave, port = start_slave(
            "slave", slave_overrides(spec), Path(tmp) / "slave.log", Path(tmp) / "port"
        )
        with stopping(slave):
            sets = master_overrides(spec, port, 0, Path(tmp) / "steps.csv") + extra
            t0 = time.monotonic()
            log_path = Path(tmp) / "master.jsonl"
            master = start_master("master", sets, log_path)
            _, status, usage = os.wait4(master.pid, 0)  # its own CPU time, from the kernel
            master.proc.returncode = os.waitstatus_to_exitcode(status)
            master.stop()
            wall = time.monotonic() - t0
        closed = [
            json.loads(line)
            for line in log_path.read_text().splitlines()
            if '"handle_closed"' in line
        ]
        steps = (
            max(0, len((Path(tmp) / "steps.csv").read_text().splitlines()) - 1)
            if (Path(tmp) / "steps.csv").exists()
            else 0
        )
    if master.returncode != 0:
        raise RuntimeError(f"master exited with {master.returncode}")
    cpu = usage.ru_utime + usage.ru_stime
    row = {
        "encoder": args.encoder,
        "rate_hz": args.rate_hz,
        "wall_s": wall,
        "cpu_s": cpu,
        "cpu_percent": 100 * cpu / wall,
        "steps": steps,
        "max_rss_mib": usage.ru_maxrss / 1024,
        "sampled_hz": closed[0]["sample_rate_hz"] if closed else None,
        "samples": closed[0]["samples"] if closed else None,
    }
    if args.encoder == "ls7366r":
        from firmware_shims.daemon.logs import configure_logging

        configure_logging("console", "error")
        row["handle_read_us"] = _read_cost_us(args.encoder)
    return BenchResult(
        NAME,
        [row],
        figures=dict(row),
        notes=["includes process start-up (imports) and the simulated chips"],
    )
