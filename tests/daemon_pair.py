"""A slave and a master daemon as real processes on 127.0.0.1 (simulated hardware), the master
running the real handle code over simulated chips (`sim_hardware`) so that its encoder counts,
ADC channels and clutch are real readings: for the status endpoint and `rcs watch` tests."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tools.procs import daemon_env, start_master, start_slave, stopping

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "RCS_CONFIG_DIR": "", "PYTHONUNBUFFERED": "1"}

#: a long, slow operator: one 100 mm target at a few mm/s takes far longer than any test
SLOW_STROKE = [
    'motion.backend="sim_hardware"',
    "motion.targets_mm=[100.0]",
    "motion.v_short_mm_s=4.0",
    "motion.v_long_mm_s=4.0",
    "motion.start_delay_s=0.2",
    "motion.pause_s=[0.0, 0.05]",
    "motion.reversal_prob=0.0",
    "motion.seed=3",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Pair:
    slave_port: int
    master_port: int
    slave: subprocess.Popen[bytes]
    master: subprocess.Popen[bytes]
    logs: Path


def rcs(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tools", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=ENV,
        cwd=ROOT,
        check=False,
    )


def master_status(pair: Pair) -> dict[str, Any]:
    out = rcs("status", "--master", "--port", str(pair.master_port), "--json")
    assert out.returncode == 0, out.stderr
    data: dict[str, Any] = json.loads(out.stdout)
    return data


def wait_for(what: str, check: Any, timeout_s: float = 60.0, every_s: float = 0.2) -> Any:
    """Poll `check()` until it returns something truthy; bounded."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(every_s)


@contextmanager
def daemon_pair(tmp: Path, master_set: list[str] = SLOW_STROKE) -> Iterator[Pair]:
    env = daemon_env(PYTHONPATH=str(ROOT))
    slave_sets = [
        "link.port=0",
        "link.plaintext=true",
        'drive.backend="sim"',
        'force.backend="sim"',
    ]
    slave, port = start_slave(
        "slave", slave_sets, tmp / "slave.jsonl", tmp / "slave.port", env=env, cwd=ROOT
    )
    with stopping(slave, timeout_s=15):
        status_port = free_port()
        master_sets = [
            f"link.port={port}",
            "link.plaintext=true",
            f"status.port={status_port}",
            "reconnect.give_up_after_s=60",
            *master_set,
        ]
        master = start_master("master", master_sets, tmp / "master.jsonl", env=env, cwd=ROOT)
        with stopping(master, timeout_s=15):
            pair = Pair(port, status_port, slave.proc, master.proc, tmp)
            wait_for(
                "the master's status endpoint",
                lambda: (
                    not master.alive()
                    or rcs("status", "--master", "--port", str(status_port)).returncode == 0
                ),
            )
            assert master.alive(), master.log_tail(3000)
            yield pair
