"""Running the product as a technician does, for the tests that need a real process: `python -m
MODULE ARGS` from the checkout, never on this machine's /etc/rcs files unless told."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from protocol.steplog import read_steplog

ROOT = Path(__file__).resolve().parents[1]
RCS = str(Path(sys.executable).with_name("rcs"))
#: the environment of a process under test: the checkout's code, no default config directory
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "RCS_CONFIG_DIR": ""}


def run_module(module: str, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    """`python -m module args` to its end (at most 60 s), its output captured as text; `env`
    adds to (or overrides) `ENV`."""
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env={**ENV, **env},
        check=False,
    )


def rcs(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
    """`rcs args` (as `run_module`)."""
    return run_module("tools", *args, **env)


def rcs_loopback(
    tmp_path: Path, *args: str, timeout_s: float = 240
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """`rcs loopback --json args` run in `tmp_path`, which must succeed: its summary and its step
    log (`tmp_path/steps.csv`)."""
    out = tmp_path / "steps.csv"
    proc = subprocess.run(
        [RCS, "loopback", "--json", "--out", str(out), *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout
    return json.loads(proc.stdout), read_steplog(out)
