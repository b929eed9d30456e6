"""The one launcher for daemon processes: `rcs-slave`, `rcs-master` and the simulated AZD-KD as
real processes (`python -m MODULE --set k=v ...`), as loopback, calibrate, chaos, the benchmarks
and the tests start them. A process writes its JSON log to a file; a slave started with
`--ready-file` says its port there once it listens; stopping is SIGTERM, then SIGKILL after a
grace period, and the log file is closed either way."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import IO, Any

_PRIORITY = re.compile(r"^<\d>")


class ProcessError(RuntimeError):
    """A daemon that did not start, or did not finish in time (the message names it);
    `returncode` is the exit code of one that exited first, else None."""

    def __init__(self, message: str, returncode: int | None = None) -> None:
        super().__init__(message)
        self.returncode = returncode


def set_args(sets: list[str]) -> list[str]:
    """`key=value` overrides as daemon arguments: `--set k1=v1 --set k2=v2 ...`."""
    out: list[str] = []
    for s in sets:
        out += ["--set", s]
    return out


def daemon_env(**extra: str) -> dict[str, str]:
    """The environment of a launched daemon: unbuffered (its log is read while it runs) and never
    on this machine's /etc/rcs files (it runs on its `--set` overrides alone)."""
    return {**os.environ, "PYTHONUNBUFFERED": "1", "RCS_CONFIG_DIR": "", **extra}


def read_log(path: Path) -> list[dict[str, Any]]:
    """A daemon's JSON log lines (a journald `<N>` priority prefix is dropped)."""
    events: list[dict[str, Any]] = []
    if not path.exists():
        return events
    for line in path.read_text(errors="replace").splitlines():
        line = _PRIORITY.sub("", line.strip())
        if line.startswith("{"):
            with contextlib.suppress(json.JSONDecodeError):
                events.append(json.loads(line))
    return events


def event_time(event: dict[str, Any]) -> float:
    """The event's wall-clock time (structlog's ISO timestamp), seconds since the epoch."""
    return datetime.fromisoformat(str(event["timestamp"]).replace("Z", "+00:00")).timestamp()


@dataclass
class DaemonProcess:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path
    _log: IO[bytes] | None = field(repr=False, default=None)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.returncode

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_tail(self, chars: int = 1500) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def kill9(self) -> float:
        """SIGKILL: no handler runs, no FIN is sent by the process itself (the kernel closes
        its sockets). Returns the wall-clock time of the kill."""
        t = time.time()
        with contextlib.suppress(ProcessLookupError):
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)
        self._close_log()
        return t

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM (the daemon halts its axes and closes cleanly), SIGKILL after `timeout_s`."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self._close_log()
        return int(self.proc.returncode)

    def wait(self, timeout_s: float) -> int:
        try:
            return int(self.proc.wait(timeout=timeout_s))
        except subprocess.TimeoutExpired as exc:
            raise ProcessError(f"{self.name} still running after {timeout_s} s") from exc
        finally:
            self._close_log()

    def events(self) -> list[dict[str, Any]]:
        return read_log(self.log_path)

    def rss_kib(self) -> int:
        return _proc_status(self.pid, "VmRSS")

    def open_fds(self) -> int:
        try:
            return len(os.listdir(f"/proc/{self.pid}/fd"))
        except OSError:
            return -1

    def _close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None


def _proc_status(pid: int, key: str) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return -1


def start(
    name: str,
    argv: list[str],
    log_path: Path,
    *,
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
) -> DaemonProcess:
    """Start `python -m ARGV...` (e.g. `["slave_daemon", "--set", ...]`), its stdout and stderr
    into `log_path`."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log = log_path.open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", *argv],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env if env is not None else daemon_env(),
        cwd=cwd,
    )
    return DaemonProcess(name, proc, log_path, log)


def wait_until_up(p: DaemonProcess, ready: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll `ready()` until true; `ProcessError` (with the log's tail) if the process exits
    first or `timeout_s` passes."""
    deadline = time.monotonic() + timeout_s
    while not ready():
        if not p.alive():
            raise ProcessError(
                f"{what}: {p.name} exited with {p.returncode} (see {p.log_path})\n{p.log_tail()}",
                p.returncode,
            )
        if time.monotonic() > deadline:
            raise ProcessError(f"{what} within {timeout_s} s (see {p.log_path})")
        time.sleep(0.01)


def start_slave(
    name: str, sets: list[str], log_path: Path, ready_file: Path, *, timeout_s: float = 30.0, **kw
) -> tuple[DaemonProcess, int]:
    """A slave daemon, once it listens: (process, its TCP port from `--ready-file`)."""
    p = start(
        name, ["slave_daemon", "--ready-file", str(ready_file), *set_args(sets)], log_path, **kw
    )
    try:
        wait_until_up(
            p,
            lambda: ready_file.exists() and bool(ready_file.read_text().strip()),
            timeout_s,
            f"{name} did not start listening",
        )
    except BaseException:
        p.stop(timeout_s=5.0)
        raise
    return p, int(ready_file.read_text().strip())


def start_master(name: str, sets: list[str], log_path: Path, **kw) -> DaemonProcess:
    return start(name, ["master_daemon", *set_args(sets)], log_path, **kw)


@contextlib.contextmanager
def stopping(*processes: DaemonProcess, timeout_s: float = 10.0) -> Iterator[None]:
    """Stop every process on the way out, whatever happens inside."""
    try:
        yield
    finally:
        for p in processes:
            p.stop(timeout_s=timeout_s)
