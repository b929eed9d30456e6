"""The step-log reader takes run labels and names any unreadable row in one line;
`rcs analyze` answers a missing file with one line and prints its summary with units."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_shims.world.plant import PlantSpec, make_effect
from firmware_shims.world.plant.generate import generate_steplog
from protocol.steplog import StepLogError, read_steplog, write_steplog
from tools.analysis.data import StepData

ROOT = Path(__file__).resolve().parents[1]


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", "analyze", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_run_labels_are_read_in_order_of_first_appearance(tmp_path) -> None:
    cols = generate_steplog(PlantSpec(sigma_mm=0.02), 3, 4, seed=0)
    labels = np.array(["trial-3", "r00", "b"])
    cols["run"] = labels[cols["run"]]
    write_steplog(tmp_path / "l.csv", cols)
    back = read_steplog(tmp_path / "l.csv")
    assert back["run"].dtype.kind == "U" and list(back["run"][::4]) == list(labels)
    data = StepData.from_columns(back)
    assert data.run_label == ("trial-3", "r00", "b")  # not sorted: the file's order
    np.testing.assert_allclose(data.start_mm, cols["slave_before_mm"][::4])
    ints = generate_steplog(PlantSpec(sigma_mm=0.02), 2, 3, seed=0)
    write_steplog(tmp_path / "i.csv", ints)
    assert read_steplog(tmp_path / "i.csv")["run"].dtype == np.int64  # as the daemons write


@pytest.mark.parametrize(
    ("column", "value", "says"),
    [
        ("t_s", "soon", "is not a number"),
        ("step", "1.5", "is not an integer"),
        ("slave_after_mm", "", "is empty"),
        ("t_s", "-1", "is negative"),
        ("sent_mm", "inf", "is not finite"),
    ],
)
def test_an_unreadable_row_is_one_line_with_file_row_column_value(
    tmp_path, column, value, says
) -> None:
    cols = generate_steplog(PlantSpec(sigma_mm=0.02), 2, 4, seed=0)
    write_steplog(tmp_path / "s.csv", cols)
    lines = (tmp_path / "s.csv").read_text().splitlines()
    header = lines[0].split(",")
    row = lines[3].split(",")  # data row 3
    row[header.index(column)] = value
    lines[3] = ",".join(row)
    (tmp_path / "s.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(StepLogError) as exc:
        read_steplog(tmp_path / "s.csv")
    msg = str(exc.value)
    assert "\n" not in msg
    assert str(tmp_path / "s.csv") in msg and "row 3" in msg and f"column {column}" in msg
    assert repr(value) in msg and says in msg


def test_cli_missing_and_unreadable_files_are_one_line(tmp_path) -> None:
    p = cli(str(tmp_path / "nope.csv"), "--json-out", str(tmp_path / "o.json"), "--no-progress")
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "nope.csv" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00garbage")
    p = cli(str(tmp_path / "bin.csv"), "--json-out", str(tmp_path / "o.json"), "--no-progress")
    assert p.returncode == 2 and p.stderr.strip().count("\n") == 0, p.stderr


def test_cli_summary_has_units_and_intervals_and_labels(tmp_path) -> None:
    spec = PlantSpec(sigma_mm=0.03, effects=[make_effect("backlash", gap_mm=0.3)])
    cols = generate_steplog(spec, 2, 200, seed=11)
    cols["run"] = np.array(["left", "right"])[cols["run"]]
    log = tmp_path / "labelled.csv"
    write_steplog(log, cols)
    out = tmp_path / "o.json"
    p = cli(
        str(log),
        "--json-out",
        str(out),
        "--out",
        str(tmp_path / "rep"),
        "--bootstrap",
        "10",
        "--no-progress",
    )
    assert p.returncode == 0, p.stderr
    assert "{" not in p.stdout  # no Python dicts
    line = next(ln for ln in p.stdout.splitlines() if ln.strip().startswith("backlash"))
    m = re.fullmatch(r"backlash gap (0\.\d+) mm \[(0\.\d+), (0\.\d+)\]", line.strip())
    assert m, p.stdout
    gap, lo, hi = map(float, m.groups())
    assert abs(gap - 0.3) < 0.03 and lo <= gap <= hi
    assert "blocked within runs" in p.stdout
    res = json.loads(out.read_text())
    assert res["run_labels"] == ["left", "right"]
    assert res["scheme"]["cv"] == "blocks_within_runs"
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "Few runs" in md and "moving blocks" in md
    assert (tmp_path / "rep" / "trajectories.png").stat().st_size > 10_000
