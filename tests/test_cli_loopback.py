"""`rcs loopback` as a user runs it: a failed run's reason printed in one line, no logs left
behind by a good run, the step log of what ran written on Ctrl-C, progress over several runs,
and the sign conventions named in the summary."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from processes import ENV, python, rcs_loopback

from protocol.steplog import read_steplog


def _rcs(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return python("-m", "tools", "loopback", *args, cwd=tmp_path, timeout_s=180)


def test_a_failed_run_prints_its_reason(tmp_path: Path) -> None:
    # valid as configuration, fails when the slave starts (a bad value is refused before:
    # test_a_bad_step_size_is_refused_before_anything_starts)
    out = _rcs(tmp_path, "--slave-set", f'drive.plant_file="{tmp_path / "none.json"}"')
    assert out.returncode == 1 and out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert "slave exited with 1 before listening" in lines[0]
    assert "cannot read plant file" in lines[0] and "none.json" in lines[0]


def test_a_good_run_labels_its_signs_and_leaves_no_logs(tmp_path: Path) -> None:
    out = _rcs(tmp_path, "--distance-mm", "20", "--runs", "2", "--out", "s.csv")
    assert out.returncode == 0, out.stderr
    assert (
        "per-step error = slave displacement − command; final error = master − slave" in out.stdout
    )
    assert "2/2" in out.stderr  # progress over the runs
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.csv"]
    kept = _rcs(tmp_path, "--distance-mm", "10", "--out", "k.csv", "--keep-logs")
    assert kept.returncode == 0 and (tmp_path / "k.logs" / "slave.jsonl").exists()


def test_ctrl_c_writes_the_step_log_of_what_ran(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools", "loopback", "--runs", "50", "--out", "x.csv"],
        cwd=tmp_path,
        env=ENV,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    logs = tmp_path / "x.logs"
    deadline = time.monotonic() + 120
    while not (logs / "master-run1.jsonl").exists():  # one stroke is done, the next runs
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    last = err.replace("\r", "\n").strip().splitlines()
    line = next(x for x in last if x.startswith("rcs loopback: interrupted"))
    assert "Traceback" not in err and "x.csv" in line
    steps = int(line.split("(")[1].split()[0])
    cols = read_steplog(tmp_path / "x.csv")
    assert steps == cols["run"].size >= 24  # the whole first stroke at least
    assert set(cols["run"].tolist()) <= {0, 1}


def test_a_bad_step_size_is_refused_before_anything_starts(tmp_path: Path) -> None:
    proc = _rcs(tmp_path, "--step-mm", "50", "--out", str(tmp_path / "s.csv"))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "translation.step_mm must be 1–10 mm" in proc.stderr
    assert list(tmp_path.iterdir()) == []  # no step log, no daemon logs


def test_the_operator_profile_s_strokes_fit_between_the_soft_limits() -> None:
    """The operator travels each target from where it retracted to (`reach(target)`, the
    paper's 30–120 mm): the carriage starts where the longest still ends inside."""
    from firmware_shims.daemon.config import load_config
    from firmware_shims.motion.config import OperatorParams
    from slave_daemon.config import SlaveConfig
    from tools.loopback import LoopbackRun, slave_overrides

    spec = LoopbackRun(profile="operator", slave_set=["compensation.kind=none"])
    cfg = load_config(SlaveConfig, None, slave_overrides(spec))
    start = cfg.drive.start_mm  # type: ignore[union-attr]
    lim = cfg.translation
    assert lim.min_mu <= start and start + max(OperatorParams().targets_mm) <= lim.max_mu
    mine = LoopbackRun(profile="operator", slave_set=["drive.start_mm=20"])
    assert "drive.start_mm=20" in slave_overrides(mine)  # an explicit start wins
    assert not any(s.startswith("drive.start_mm=15") for s in slave_overrides(mine))


@pytest.mark.timeout(300)
@pytest.mark.parametrize("profile", ["operator", "operator-steer"])
def test_the_operator_profiles_run_their_whole_travel(tmp_path: Path, profile: str) -> None:
    """`rcs loopback --profile operator` as a user runs it: every commanded millimetre executed
    (it gave up 14 mm as OUT_OF_LIMITS when the carriage started 2 mm inside the lower limit and
    the paper's 120 mm stroke then ended 2 mm past the upper one)."""
    _, steps = rcs_loopback(tmp_path, "--profile", profile)  # exit 0: nothing given up
    assert len(steps["status"]) > 50 and set(steps["status"]) == {"DONE"}
