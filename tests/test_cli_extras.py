"""`pip install .` on a daemon Pi pulls no plotting, ONNX-building or training packages, the
README's first command (`rcs loopback`) works without them, and a command that needs one says
what to install instead of a traceback."""

from __future__ import annotations

import os
import subprocess
import tomllib
from pathlib import Path

from processes import ROOT, python

HEAVY = ("matplotlib", "onnx", "torch")


def _base_name(req: str) -> str:
    for sep in "<>=![ ;":
        req = req.split(sep)[0]
    return req.strip().lower()


def test_base_dependencies_leave_the_offline_packages_to_extras() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    base = {_base_name(r) for r in project["dependencies"]}
    assert not base & set(HEAVY), base
    extras = project["optional-dependencies"]
    assert {_base_name(r) for r in extras["tools"]} >= {"matplotlib", "onnx"}
    assert {_base_name(r) for r in extras["train"]} >= {"torch", "onnx"}
    assert "rcs-teleop[tools]" in extras["dev"]  # the README's `.[dev,train]` gets them all


def _blocked(tmp_path: Path) -> dict[str, str]:
    """An environment in which the heavy packages are not installed (they raise as a missing
    package does), for this process and the daemons it starts."""
    block = tmp_path / "blocked"
    for name in HEAVY:
        (block / name).mkdir(parents=True)
        (block / name / "__init__.py").write_text(
            f"raise ModuleNotFoundError({'No module named ' + repr(name)!r}, name={name!r})\n"
        )
    return {**os.environ, "PYTHONPATH": f"{block}{os.pathsep}{ROOT}", "RCS_CONFIG_DIR": ""}


def _rcs(env: dict[str, str], *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return python("-m", "tools", *args, env=env, cwd=cwd, timeout_s=120)


def test_loopback_runs_without_plotting_onnx_or_torch(tmp_path: Path) -> None:
    env = _blocked(tmp_path)
    probe = python("-c", "import matplotlib", env=env)
    assert probe.returncode != 0  # the block works
    out = _rcs(
        env, "loopback", "--distance-mm", "20", "--out", str(tmp_path / "s.csv"), cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "loopback: 1 run(s), 4 steps" in out.stdout


def test_commands_that_need_an_extra_say_what_to_install(tmp_path: Path) -> None:
    env = _blocked(tmp_path)
    cases = [
        (
            ["train", "--record", str(tmp_path / "r.csv"), "--out", str(tmp_path / "m.onnx")],
            "rcs-teleop[train]",
        ),
        (["evaluate", "--runs", "1", "--out", str(tmp_path / "ev")], "rcs-teleop[train]"),
        (["bench", "training"], "rcs-teleop[train]"),
        (["analyze", "--paper", "--out", str(tmp_path / "an")], "rcs-teleop[tools]"),
    ]
    for args, extra in cases:
        out = _rcs(env, *args, cwd=tmp_path)
        assert out.returncode == 1, (args, out.stderr)
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in out.stderr, (args, out.stderr)
        assert f"pip install '{extra}'" in lines[0], (args, lines)
