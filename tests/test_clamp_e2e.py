"""The clamp interlock end to end: real slave and master processes over TCP (rcs loopback).
The operator opens the clamp lever mid-stroke and keeps moving: the master sends `Clamp`, the
slave opens its clamp and refuses translation with CLAMP_OPEN, the master gives that motion up
(it never moves later); the lever closes, the clamp closes, steps are executed again."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from clamp_runs import lever_run

from tools.loopback import run_loopback
from tools.procs import read_log

OPEN_S, CLOSE_S = 1.2, 2.2  # script time of the lever's open span


@pytest.mark.parametrize("backend", ["operator", "sim_hardware"])
def test_clamp_open_refuses_translation_in_loopback(tmp_path: Path, backend: str) -> None:
    spec = lever_run(backend, OPEN_S, CLOSE_S)
    result = run_loopback(spec, tmp_path / "clamp.csv")
    assert result.exit_codes == [0]
    events = read_log(result.logs_dir / "master-run0.jsonl")
    clamp = [(e["closed"], e["status"]) for e in events if e.get("event") == "clamp_ack"]
    assert clamp == [(False, "DONE"), (True, "DONE")]
    refused = [e for e in events if e.get("event") == "step_rejected"]
    assert refused and all(e["reason"] == "CLAMP_OPEN" for e in refused)
    assert all(e["axis"] == "TRANSLATION" for e in refused)
    slave = read_log(result.logs_dir / "slave.jsonl")
    assert [e["closed"] for e in slave if e.get("event") == "clamp"] == [False, True]

    cols = result.columns
    done = cols["status"] == "DONE"
    t = cols["t_s"][done]
    # nothing executed while the clamp was open (a sampling period of slack either side)
    assert not np.any((t > OPEN_S + 0.05) & (t < CLOSE_S - 0.05))
    assert np.any(t < OPEN_S) and np.any(t > CLOSE_S)
    # the refused travel was given up, not sent late: the slave did less than the knob
    executed = float(cols["cmd_mm"][done].sum())
    assert 5.0 < executed < 45.0 - 2.0
