"""End to end, as a user runs it: `rcs loopback` starts the two daemons as OS processes over TCP
on 127.0.0.1 and the simulated robot; the step log and the summary must agree with the motion
and with the simulated plant's statistics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from processes import rcs_loopback, rcs_script
from scipy import stats

from firmware_shims.world.profiles import VaryingProfile
from protocol.steplog import REQUIRED_COLUMNS, read_steplog


def loopback(tmp_path: Path, *args: str) -> tuple[dict, dict]:
    summary, cols = rcs_loopback(tmp_path, *args)
    assert list(cols)[: len(REQUIRED_COLUMNS)] == list(REQUIRED_COLUMNS)
    return summary, cols


def _open_loop_on_stiction(tmp_path: Path) -> list[str]:
    """The loopback options of an open-loop run (no compensator, no feedback) on a plant that
    loses 0.3 mm on every step (its file written in `tmp_path`)."""
    from firmware_shims.world.plant import PlantSpec, make_effect

    plant = tmp_path / "stiction.json"
    PlantSpec(sigma_mm=0.01, effects=[make_effect("stiction", loss_mm=0.3)]).dump(plant)
    return ["--plant", str(plant), "--compensator", "none", "--no-feedback"]


def test_uniform_profile_end_to_end(tmp_path: Path) -> None:
    summary, cols = loopback(
        tmp_path, "--profile", "uniform", "--step-mm", "5", "--distance-mm", "120"
    )
    assert summary["steps"] == 24 and cols["run"].size == 24
    assert np.allclose(cols["cmd_mm"], 5.0)
    # the commanded displacements add up to the master's travel
    assert sum(summary["commanded_sum_mm"]) == pytest.approx(120.0, abs=1e-3)
    assert summary["master_travel_mm"][0] == pytest.approx(120.0, abs=1e-3)
    # each step starts where the last one ended: the slave's positions chain
    assert np.allclose(cols["slave_before_mm"][1:], cols["slave_after_mm"][:-1])
    assert (cols["status"] == "DONE").all()


def test_varying_profile_sends_the_operators_increments(tmp_path: Path) -> None:
    summary, cols = loopback(
        tmp_path,
        "--profile",
        "varying",
        "--steps-mm",
        "3:5",
        "--seed",
        "4",
        "--master-set",
        "motion.pause_s=1.5",
    )
    expected = VaryingProfile(120.0, (3.0, 5.0), seed=4 * 1000).increments_mm
    assert summary["steps"] == len(expected)
    assert np.allclose(cols["cmd_mm"], expected, atol=2e-3)
    assert sum(summary["commanded_sum_mm"]) == pytest.approx(120.0, abs=1e-3)


def test_varying_increments_do_not_depend_on_the_machines_load(tmp_path: Path) -> None:
    """Load, emulated: at 60 times real time the default 0.4 s pause lasts 7 ms of wall time, less
    than a step's round trip or a scheduling gap, so increments meet a busy link or a late
    sample (before the fix this merged them into 6-10 mm steps from the third on). Still each
    step is one asked increment (inside 3:5 but the last, which is what is left of the
    distance), each sent at the operator's speed or less."""
    summary, cols = loopback(
        tmp_path, "--profile", "varying", "--steps-mm", "3:5", "--seed", "4", "--time-scale", "60"
    )
    expected = VaryingProfile(120.0, (3.0, 5.0), seed=4 * 1000).increments_mm
    assert summary["steps"] == len(expected)
    assert np.allclose(cols["cmd_mm"], expected, atol=2e-3)
    assert np.all((cols["cmd_mm"][:-1] > 3.0 - 2e-3) & (cols["cmd_mm"][:-1] < 5.0 + 2e-3))
    assert np.all(np.abs(cols["master_v_mm_s"]) <= 10.0 + 0.1)
    assert (cols["status"] == "DONE").all()


def test_errors_match_the_in_silico_model(tmp_path: Path) -> None:
    """Paper Eq. 5 with sigma = 0.5 mm: the per-step errors must be N(0, 0.5^2). The strokes
    stay 10 mm clear of the soft limits, so the random walk of the carriage never meets them;
    open loop, the walk is a following error by design, so its limit is lifted."""
    sigma = 0.5
    summary, cols = loopback(
        tmp_path,
        "--compensator",
        "none",
        "--no-feedback",
        "--sigma-mm",
        str(sigma),
        "--runs",
        "4",
        "--seed",
        "3",
        "--time-scale",
        "20",
        "--distance-mm",
        "100",
        "--slave-set",
        "drive.start_mm=25",
        "--slave-set",
        "translation.following_error_mm=50",
    )
    n = summary["steps"]
    assert n == 4 * 20 and summary["runs"] == 4
    err = (cols["slave_after_mm"] - cols["slave_before_mm"]) - cols["cmd_mm"]
    assert abs(err.mean()) < 4 * sigma / math.sqrt(n)
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], n - 1) / (n - 1)
    assert lo < err.var(ddof=1) / sigma**2 < hi
    assert stats.shapiro(err).pvalue > 0.001
    # the summary reports the same figures as the log
    assert summary["max_abs_step_error_mm"] == pytest.approx(np.abs(err).max())
    for run in range(4):
        m = cols["run"] == run
        expected = cols["master_mm"][m][-1] - cols["slave_after_mm"][m][-1]
        assert summary["final_error_mm"][run] == pytest.approx(expected)
    # odd runs retract: commanded sums alternate in sign
    assert summary["commanded_sum_mm"] == pytest.approx([100.0, -100.0, 100.0, -100.0], abs=1e-3)


def test_plain_loopback_needs_no_options(tmp_path: Path) -> None:
    proc = rcs_script("loopback", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "step log:" in proc.stdout
    (log,) = tmp_path.glob("steplog-*.csv")
    assert read_steplog(log)["run"].size == 24


def test_loopback_runs_the_simulated_driver_with_a_plant_file(tmp_path: Path) -> None:
    """`--plant FILE` reaches the register-level simulated drive: 0.3 mm lost on every step
    (7 mm over the stroke, open loop: past the following-error limit, here lifted)."""
    summary, cols = loopback(
        tmp_path,
        *_open_loop_on_stiction(tmp_path),
        "--slave-set",
        "translation.following_error_mm=20",
    )
    err = (cols["slave_after_mm"] - cols["slave_before_mm"]) - cols["cmd_mm"]
    assert summary["steps"] == 24
    assert err.mean() == pytest.approx(-0.3, abs=0.02)  # drive resolution is 0.006 mm
    assert summary["final_error_mm"][0] == pytest.approx(24 * 0.3, abs=0.2)


def _fail(tmp_path: Path, *args: str) -> tuple[str, Path]:
    out = tmp_path / "steps.csv"
    proc = rcs_script("loopback", "--out", str(out), *args, cwd=tmp_path)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    # one line for the person (a progress bar over several runs may stand beside it)
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("rcs loopback:")]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0], out


def test_loopback_fails_naming_the_run_whose_travel_was_not_executed(tmp_path: Path) -> None:
    """Run 0 asks for 200 mm from 15 mm, past the slave's 135 mm soft limit: the slave refuses
    what lies beyond, the master exits 1 saying how much, `rcs loopback` names the run and that
    reason and runs no more. The step log of the run is kept for a look."""
    line, out = _fail(tmp_path, "--runs", "3", "--distance-mm", "200", "--velocity-mm-s", "40")
    assert line.startswith(
        "rcs loopback: run 0: master exited with 1: commanded travel not executed: "
    ), line
    # the limit, or a drive fault if the loaded machine starved the simulated drive first
    assert "(OUT_OF_LIMITS " in line or "FAULT/DRIVE_" in line, line
    assert "1 of 3 run(s)" in line
    cols = read_steplog(out)
    assert set(cols["run"].tolist()) == {0} and cols["run"].size > 0


def test_a_carriage_that_drifts_from_its_command_latches_a_following_error(
    tmp_path: Path,
) -> None:
    """Open loop on a plant that loses 0.3 mm a step the carriage drifts from the command; at
    the 3 mm following-error limit the slave halts and latches FOLLOWING_ERROR, and the master
    says so (its exit line, the step log's status and reason)."""
    line, out = _fail(tmp_path, *_open_loop_on_stiction(tmp_path), "--time-scale", "50")
    assert "FAULT/FOLLOWING_ERROR" in line, line
    cols = read_steplog(out)
    assert cols["status"][-1] == "FAULT" and cols["reason"][-1] == "FOLLOWING_ERROR"
    assert (cols["status"][:-1] == "DONE").all()
    drift = cols["target_mm"] - cols["slave_after_mm"]
    assert np.abs(drift[:-1]).max() <= 3.0  # no step ended past the limit before the fault
    assert abs(drift[-1]) <= 3.0 + 0.3 + 0.05  # the faulting step: one step's loss past it


def test_loopback_fails_on_a_run_with_no_steps(tmp_path: Path) -> None:
    line, _ = _fail(tmp_path, "--master-set", "motion.distance_mm=0.0")  # the hand never moves
    assert line.startswith("rcs loopback: run 0: missing, no step in its step log"), line


def test_a_faulted_step_names_the_run_and_the_reason(tmp_path: Path) -> None:
    """Even a master that exits 0 cannot hide a step that is not DONE from `rcs loopback`."""
    from protocol.steplog import StepLogWriter
    from tools.loopback import run_failure

    part, mlog = tmp_path / "run3.csv", tmp_path / "master-run3.jsonl"
    mlog.write_text("")
    with StepLogWriter(part) as log:
        for i, status in enumerate(["DONE", "FAULT"]):
            log.write(
                {
                    "run": 3,
                    "step": i,
                    "t_s": 0.1 * i,
                    "master_mm": 5.0 * (i + 1),
                    "cmd_mm": 5.0,
                    "master_v_mm_s": 10.0,
                    "sent_mm": 5.0,
                    "slave_before_mm": 15.0 + 5 * i,
                    "slave_after_mm": 20.0 + 5 * i,
                    "status": status,
                    "reason": "DRIVE_TIMEOUT" if i else "NONE",
                }
            )
    why = run_failure(3, 0, part, mlog)
    assert why is not None and why.startswith("run 3: faulted, step 1 FAULT/DRIVE_TIMEOUT")
    assert run_failure(3, 0, tmp_path / "none.csv", mlog).startswith("run 3: missing")


def test_a_link_timeout_set_for_the_slave_reaches_the_master_too(tmp_path: Path) -> None:
    """Both ends must share the link timeout (the master refuses a slave that advertises
    another): `rcs loopback --slave-set link.link_timeout_s=…` sets it on the master as well."""
    from tools.loopback import LoopbackRun, master_overrides

    spec = LoopbackRun(slave_set=["link.link_timeout_s=0.8"])
    assert "link.link_timeout_s=0.8" in master_overrides(spec, 1234, 0, tmp_path / "log.csv")
    plain = master_overrides(LoopbackRun(), 1, 0, tmp_path / "log.csv")
    assert not any(s.startswith("link.link_timeout_s") for s in plain)
