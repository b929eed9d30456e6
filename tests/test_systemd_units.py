"""The Pi side as systemd sees it: the README's offline check of the units (verify and an
exposure of 2.0 or lower), priorities on every daemon line when stderr is the journal, and the
slave's compensation model running under the kernel's MemoryDenyWriteExecute."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tools.loopback import LoopbackRun, master_overrides, slave_overrides

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _env(**extra: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "RCS_CONFIG_DIR": "", **extra}


def test_verify_script_as_written_passes_with_exposure_at_most_2() -> None:
    assert shutil.which("systemd-analyze"), "systemd-analyze is needed (.ci/run installs it)"
    env = _env(PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    env.pop("RCS_BIN", None)
    out = subprocess.run(
        [str(ROOT / "systemd" / "verify.sh")],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        check=False,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    scores = [
        float(line.split("service: ")[-1].split()[0])
        for line in out.stdout.splitlines()
        if "exposure level" in line
    ]
    assert len(scores) == 2 and all(s <= 2.0 for s in scores), out.stdout


def test_units_name_the_journal_prefix_and_the_runtime_directory() -> None:
    for unit in ("rcs-slave.service", "rcs-master.service"):
        text = (ROOT / "systemd" / unit).read_text()
        for key in (
            "SyslogLevelPrefix=yes",
            "StandardError=journal",
            "RuntimeDirectory=rcs",
            "MemoryDenyWriteExecute=yes",
            "SystemCallFilter=@system-service",
        ):
            assert key in text.splitlines(), (unit, key)
    assert "DeviceAllow=/dev/gpiochip0 rw" in (ROOT / "systemd" / "rcs-slave.service").read_text()


def _run_with_journal_stderr(tmp_path: Path, args: list[str], journal: bool) -> list[str]:
    err = tmp_path / f"stderr-{journal}.txt"
    err.touch()
    st = os.stat(err)
    extra = {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"} if journal else {}
    with err.open("w") as f:  # the same inode: what systemd hands the daemon as fd 2
        subprocess.run(
            [sys.executable, "-m", "slave_daemon", *args],
            stderr=f,
            stdout=subprocess.DEVNULL,
            timeout=60,
            env=_env(**extra),
            check=False,
        )
    return err.read_text().splitlines()


def test_every_daemon_line_carries_its_priority_on_the_journal(tmp_path: Path) -> None:
    # a real drive on a port that does not exist: info, a library warning, then errors
    args = [
        "--set",
        'drive.backend="azd_kd"',
        "--set",
        f'drive.port="{tmp_path}/no-tty"',
        "--set",
        'clamp.backend="none"',
        "--set",
        "link.port=0",
        "--set",
        "link.plaintext=true",
    ]
    lines = _run_with_journal_stderr(tmp_path, args, journal=True)
    assert lines and all(line[:3] in ("<3>", "<4>", "<6>", "<7>") for line in lines), lines
    by_priority: dict[str, list[str]] = {}
    for line in lines:
        by_priority.setdefault(line[:3], []).append(line[3:])
    assert by_priority["<6>"] and by_priority["<3>"]
    for rest in by_priority["<6>"]:
        assert json.loads(rest)["level"] == "info"
    errors = by_priority["<3>"]
    assert any(json.loads(e).get("event") == "startup_failed" for e in errors if e[0] == "{")
    assert any(e.startswith("rcs-slave: cannot start: drive: cannot open") for e in errors)
    # not on the journal (a terminal, loopback's files): plain JSON lines
    plain = _run_with_journal_stderr(tmp_path, args, journal=False)
    assert plain and not any(line.startswith("<") for line in plain)
    json.loads(plain[0])


def test_a_crash_on_the_journal_is_one_critical_line(tmp_path: Path) -> None:
    err = tmp_path / "stderr.txt"
    err.touch()
    st = os.stat(err)
    code = (
        "from firmware_shims.daemon.logs import configure_logging\n"
        "configure_logging('json', 'info')\nraise RuntimeError('boom')\n"
    )
    with err.open("w") as f:
        proc = subprocess.run(
            [sys.executable, "-c", code],
            stderr=f,
            timeout=60,
            check=False,
            env=_env(JOURNAL_STREAM=f"{st.st_dev}:{st.st_ino}"),
        )
    assert proc.returncode == 1
    lines = err.read_text().splitlines()
    assert len(lines) == 1 and lines[0].startswith("<2>"), lines
    event = json.loads(lines[0][3:])
    assert event["event"] == "uncaught_exception" and "RuntimeError: boom" in event["exception"]


MDWE_WRAPPER = """
import ctypes, mmap, runpy, sys
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(65, 1, 0, 0, 0) != 0:  # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
    sys.exit(77)
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    sys.exit(78)  # MDWE is not in force: the test would prove nothing
except OSError:
    pass
module = sys.argv[1]
sys.argv = [module, *sys.argv[2:]]
runpy.run_module(module, run_name="__main__")
"""


def test_both_daemons_run_under_memory_deny_write_execute(tmp_path: Path) -> None:
    spec = LoopbackRun(distance_mm=20.0, step_mm=5.0, time_scale=20.0)
    ready = tmp_path / "port"
    wrapper = tmp_path / "mdwe.py"
    wrapper.write_text(MDWE_WRAPPER)
    sets = [x for s in slave_overrides(spec) for x in ("--set", s)]
    with (tmp_path / "slave.log").open("w") as log:
        slave = subprocess.Popen(
            [sys.executable, str(wrapper), "slave_daemon", "--ready-file", str(ready), *sets],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=_env(),
        )
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            code = slave.poll()
            if code == 77:
                pytest.skip("this kernel has no PR_SET_MDWE (Linux < 6.3)")
            assert code is None, (tmp_path / "slave.log").read_text()[-2000:]
            assert time.monotonic() < deadline, "slave not ready"
            time.sleep(0.05)
        steplog = tmp_path / "run.csv"
        msets = [
            x
            for s in master_overrides(spec, int(ready.read_text()), 0, steplog)
            for x in ("--set", s)
        ]
        master = subprocess.run(
            [sys.executable, str(wrapper), "master_daemon", *msets],
            capture_output=True,
            text=True,
            timeout=60,
            env=_env(),
            check=False,
        )
        assert master.returncode == 0, master.stderr[-2000:]
    finally:
        slave.terminate()
        slave.wait(10)
    events = [
        json.loads(x)
        for x in (tmp_path / "slave.log").read_text().splitlines()
        if x.startswith("{")
    ]
    comp = [e for e in events if e.get("event") == "compensator"]
    assert comp and comp[0]["model_id"].startswith("gru-")  # the ONNX model, run under MDWE
    rows = steplog.read_text().splitlines()
    assert len(rows) - 1 == 4 and all(",DONE," in r for r in rows[1:])


def test_the_master_unit_allows_both_counter_chips_the_default_config_opens() -> None:
    from firmware_shims.motion.config import HardwareMotionConfig

    unit = (ROOT / "systemd" / "rcs-master.service").read_text()
    allowed = {
        line.split("=", 1)[1].split()[0]
        for line in unit.splitlines()
        if line.startswith("DeviceAllow=")
    }
    cfg = HardwareMotionConfig(backend="hardware")
    for cs in (cfg.translation_cs, cfg.rotation_cs):
        assert f"/dev/spidev{cfg.spi_bus}.{cs}" in allowed
