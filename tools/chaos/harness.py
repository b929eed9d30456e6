"""Real processes for the chaos scenarios: the slave and master daemons as a Pi runs them
(`python -m slave_daemon`, `python -m master_daemon`), the simulated AZD-KD in a process of its
own (as a real drive is: it outlives a killed slave), in one scratch folder, all stopped on exit.
Launching, logs and what the kernel says about a process are `tools.procs`'."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from tools.procs import (
    DaemonProcess,
    ProcessError,
    daemon_env,
    start,
    start_master,
    start_slave,
    wait_until_up,
)


class Harness:
    """Starts processes in one scratch folder and stops every one of them on exit."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.processes: list[DaemonProcess] = []
        self.env = daemon_env()
        self._n = 0

    def __enter__(self) -> Harness:
        return self

    def __exit__(self, *exc: object) -> None:
        for p in self.processes:
            p.stop(timeout_s=5.0)

    def _log_path(self, name: str) -> Path:
        self._n += 1
        return self.workdir / f"{self._n:02d}-{name}.jsonl"

    def _keep(self, p: DaemonProcess) -> DaemonProcess:
        self.processes.append(p)
        return p

    # -- the three programs --------------------------------------------------------------------
    def drive(
        self, *, sigma_mm: float = 0.0, time_scale: float = 1.0
    ) -> tuple[DaemonProcess, Path, Path]:
        """The simulated AZD-KD in its own process on a pty; returns (process, device, stats)."""
        link = self.workdir / f"ttyAZD{self._n + 1}"
        stats = self.workdir / f"drive{self._n + 1}.json"
        argv = ["tools.chaos.drive_process", "--link", str(link), "--stats", str(stats)]
        argv += ["--sigma-mm", str(sigma_mm), "--time-scale", str(time_scale)]
        p = self._keep(start("drive", argv, self._log_path("drive"), env=self.env))
        wait_until_up(p, link.exists, 20.0, "the simulated drive did not come up")
        return p, link, stats

    def slave(self, sets: list[str], *, name: str = "slave") -> tuple[DaemonProcess, int]:
        ready = self.workdir / f"{name}-{self._n + 1}.port"
        p, port = start_slave(name, sets, self._log_path(name), ready, env=self.env)
        return self._keep(p), port

    def master(self, sets: list[str], *, name: str = "master") -> DaemonProcess:
        return self._keep(start_master(name, sets, self._log_path(name), env=self.env))


def wait_until(
    cond: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.01
) -> float:
    """Poll `cond` until true; returns the wall-clock time it became true."""
    deadline = time.monotonic() + timeout_s
    while True:
        if cond():
            return time.time()
        if time.monotonic() > deadline:
            raise ProcessError(f"timed out ({timeout_s} s) waiting for {what}")
        time.sleep(poll_s)
