"""Running the product as a technician does, for the tests that need a real process: `python -m
MODULE ARGS` from the checkout, never on this machine's /etc/rcs files unless told."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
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
