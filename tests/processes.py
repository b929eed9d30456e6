"""Running the product as a technician does, for the tests that need a real process: `python -m
MODULE ARGS` from the checkout, never on this machine's /etc/rcs files unless told."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from protocol.steplog import read_steplog

ROOT = Path(__file__).resolve().parents[1]
RCS = str(Path(sys.executable).with_name("rcs"))
#: the environment of a process under test: the checkout's code, no default config directory
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "RCS_CONFIG_DIR": ""}


def python(
    *args: str,
    cwd: Path = ROOT,
    env: Mapping[str, str] = ENV,
    timeout_s: float = 60,
    stdout: int | None = subprocess.PIPE,
) -> subprocess.CompletedProcess[str]:
    """`python args` (this interpreter) to its end, stdout (unless redirected) and stderr captured
    as text; the exit code is the caller's to judge."""
    return subprocess.run(
        [sys.executable, *args],
        stdout=stdout,
        stderr=subprocess.PIPE,
        text=True,
        timeout=timeout_s,
        cwd=cwd,
        env=dict(env),
        check=False,
    )


def run_module(module: str, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    """`python -m module args` to its end (at most 60 s), its output captured as text; `env`
    adds to (or overrides) `ENV`."""
    return python("-m", module, *args, env={**ENV, **env})


def rcs(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
    """`rcs args` (as `run_module`)."""
    return run_module("tools", *args, **env)


def rcs_script(*args: str, cwd: Path, timeout_s: float = 240) -> subprocess.CompletedProcess[str]:
    """The installed `rcs` script with `args` in `cwd`, in this process's own environment (as
    a user runs it, config directory and all)."""
    return subprocess.run(
        [RCS, *args], capture_output=True, text=True, timeout=timeout_s, cwd=cwd, check=False
    )


def rcs_loopback(
    tmp_path: Path, *args: str, timeout_s: float = 240
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """`rcs loopback --json args` run in `tmp_path`, which must succeed: its summary and its step
    log (`tmp_path/steps.csv`)."""
    out = tmp_path / "steps.csv"
    proc = rcs_script(
        "loopback", "--json", "--out", str(out), *args, cwd=tmp_path, timeout_s=timeout_s
    )
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout
    return json.loads(proc.stdout), read_steplog(out)
