"""`rcs calibrate` end to end, as a lab runs it: the slave daemon is an OS process whose
simulated robot is unlike the reference robot, and `rcs calibrate`, `rcs model` and `rcs status`
are other processes talking to it over TCP.

Small budgets keep it bounded (a few hundred excitation steps, few epochs): enough to tell a
model that fits from one that does not, not the benchmark's figures (`rcs bench calibrate`).
Both tests are marked `heavy` (about 30 s and 20 s here, twice that on a loaded machine): they
stay in the default suite, and `-m 'not heavy'` leaves them out of a quick run.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tools.bench.calibrate import robot_plant
from tools.calibrate.pipeline import LOOPBACK_SETS, loopback_slave

RCS = str(Path(sys.executable).with_name("rcs"))
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def rcs(*args: str, cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [RCS, *args], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=ENV
    )


@contextlib.contextmanager
def robot_slave(tmp_path: Path, robot: str) -> Iterator[Any]:
    """A slave daemon process on the bench robot `robot`, with a model store of its own."""
    plant = tmp_path / "robot.json"
    robot_plant(robot).dump(plant)
    store = tmp_path / "store"
    extra = [f'compensation.store_dir="{store}"', *LOOPBACK_SETS]
    with loopback_slave(plant, tmp_path / "logs", time_scale=50.0, seed=1, extra=extra) as target:
        yield target


def status(port: int, cwd: Path) -> dict:
    proc = rcs("status", "--port", str(port), "--json", cwd=cwd)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.mark.heavy  # ~65 s here: a slave, calibrate (training the residual too), status, model
@pytest.mark.timeout(300)  # its calibrate may take 240 s on a loaded machine
def test_calibrate_deploys_without_restart_and_rollback_restores(tmp_path: Path) -> None:
    """A robot 4 % short with a saturation knee at 2 mm, stiction and backlash: the shipped
    model falls short on every step. The candidate is accepted and deployed into the running
    slave; a rollback brings the shipped model back."""
    with robot_slave(tmp_path, "combined") as target:
        port = str(target.port)
        sock = str(target.unix_path)  # the model store needs the admin role: the admin socket
        first = status(target.port, tmp_path)
        shipped = first["model_id"]
        assert shipped.startswith("gru-") and first["extra"]["compensation"]["mode"] == "on"
        out = tmp_path / "result.json"
        args = f"calibrate --port {port} --socket {sock} --time-scale 50 --steps 400"
        args += " --epochs 40 --sim-steps 1500"
        args += f" --runs 6 --work {tmp_path / 'work'} --json-out {out} --no-progress"
        proc = rcs(*args.split(), cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-3000:]
        res = json.loads(out.read_text())
        assert res["steps_recorded"] >= 360  # the budget, less steps shortened to nothing
        assert res["oracle"] is None  # the true plant of a real robot is unknown
        assert res["accepted"] and res["deployed"], res["acceptance"]
        assert res["active_model_id_after"] == f"{res['model_id']}+fb" != shipped
        before, after = res["before"], res["after"]
        assert after["step_max_mm"] < before["step_max_mm"]
        assert after["end_max_mm"] < before["end_max_mm"]
        assert after["step_median_mm"] < 0.5 * before["step_median_mm"]
        assert {"step_saturation"} <= {e["name"] for e in res["effects"]}
        assert Path(res["report"]).is_file() and "accepted" in Path(res["report"]).read_text()
        # the same slave process, never restarted, now runs the candidate
        now = status(target.port, tmp_path)
        assert now["model_id"] == res["active_model_id_after"]
        assert now["uptime_s"] > first["uptime_s"] and now["steps_done"] > res["steps_recorded"]
        listing = rcs("model", "list", "--socket", sock, "--json", cwd=tmp_path)
        assert res["model_id"] in listing.stdout
        proc = rcs("model", "rollback", "--socket", sock, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        assert status(target.port, tmp_path)["model_id"] == shipped
        # and forward again, by id
        proc = rcs("model", "activate", res["model_id"], "--socket", sock, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        assert status(target.port, tmp_path)["model_id"] == res["active_model_id_after"]
        slave_log = (tmp_path / "logs" / "slave.jsonl").read_text().splitlines()
        assert sum('"listening"' in line for line in slave_log) == 1  # one start, no restart


@pytest.mark.heavy  # ~20 s here: two slaves and calibrate
@pytest.mark.timeout(300)  # its calibrate may take 240 s on a loaded machine
def test_loopback_refuses_a_bad_candidate(tmp_path: Path) -> None:
    """`rcs calibrate --loopback`: a GRU candidate trained on a few dozen steps for one epoch is
    worse than the shipped model; it is refused, not deployed, and the report says so."""
    plant = tmp_path / "robot.json"
    robot_plant("combined").dump(plant)
    out = tmp_path / "result.json"
    args = f"calibrate --loopback --plant {plant} --steps 60 --epochs 1 --sim-steps 0 --runs 4"
    args += " --candidate gru"
    args += f" --work {tmp_path / 'work'} --json-out {out} --no-progress"
    proc = rcs(*args.split(), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert not res["accepted"] and not res["deployed"], (res["before"], res["after"])
    # it is refused because it is worse, not for want of evidence
    assert res["after"]["step_median_mm"] > res["before"]["step_median_mm"], res["after"]
    assert res["active_model_id_after"] == res["active_model_id_before"]
    assert res["active_model_id_after"] != f"{res['model_id']}+fb"
    assert res["oracle"]["step_max_mm"] < res["before"]["step_max_mm"]  # the oracle ran
    # the twins (the same noise step for step) rank them the same way
    same = res["same_noise"]
    assert same["oracle"] == res["oracle"]
    assert same["after"]["step_median_mm"] > same["before"]["step_median_mm"], same
    assert same["before"]["step_max_mm"] > same["oracle"]["step_max_mm"], same
    # and the bad candidate is measured against it run by run: worse beyond the noise
    vs = res["versus_oracle"]["step_max"]
    assert vs["gain_mm"] < 0 and -vs["gain_mm"] > 2 * vs["se_mm"], vs
    assert "refused" in proc.stdout and "not deployed" in proc.stdout
    assert set(res["stages_s"]) == {
        "excitation",
        "analysis",
        "training",
        "validation",
        "deploy",
        "report",
    }


def test_loopback_refuses_a_bad_plant_file_in_one_line(tmp_path: Path) -> None:
    """Before any slave starts: an unknown effect, and a file that is not JSON."""
    bad = tmp_path / "bad.json"
    bad.write_text('{"effects": [{"name": "warp"}]}')
    junk = tmp_path / "junk.json"
    junk.write_text("not json")
    for path, why in ((bad, "not a plant file: effects.0"), (junk, "cannot read plant file")):
        proc = rcs("calibrate", "--loopback", "--plant", str(path), cwd=tmp_path, timeout=60)
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and why in lines[0], proc.stderr
        assert not any(tmp_path.glob("calibrate-*"))  # no work directory: nothing started


@pytest.mark.heavy  # ~40 s here: a slave, calibrate, status, model
@pytest.mark.timeout(300)  # its calibrate may take 240 s on a loaded machine
def test_plant_plus_learned_on_a_world_robot_deploys_and_rolls_back(tmp_path: Path) -> None:
    """A robot with smooth hysteresis (world-only physics) beside the reference robot's library
    effects: the plant + learned residual candidate is one ONNX artefact, run by the running
    slave as one compensator after deployment (no restart), and a rollback restores the shipped
    model."""
    with robot_slave(tmp_path, "hysteresis") as target:
        port, sock = str(target.port), str(target.unix_path)
        shipped = status(target.port, tmp_path)["model_id"]
        out = tmp_path / "result.json"
        args = f"calibrate --port {port} --socket {sock} --time-scale 50 --steps 400"
        args += " --epochs 40 --sim-steps 0 --candidate plant+gru --deploy"
        args += f" --runs 4 --work {tmp_path / 'work'} --json-out {out} --no-progress"
        proc = rcs(*args.split(), cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-3000:]
        res = json.loads(out.read_text())
        assert res["training"]["kind"] == "plant+gru", res["training"]["kind_reason"]
        assert "plant_plus_learned" in res["training"]["metrics"]
        assert res["model_id"].startswith("gru-") and res["deployed"]
        assert res["after"]["step_max_mm"] < res["before"]["step_max_mm"], res
        assert status(target.port, tmp_path)["model_id"] == f"{res['model_id']}+fb"
        proc = rcs("model", "rollback", "--socket", sock, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        assert status(target.port, tmp_path)["model_id"] == shipped
        slave_log = (tmp_path / "logs" / "slave.jsonl").read_text().splitlines()
        assert sum('"listening"' in line for line in slave_log) == 1  # one start, no restart
