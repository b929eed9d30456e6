"""`rcs drive jog / home / zero / stop / reset` as a technician runs them: real `rcs` processes
talking Modbus RTU over a pty to the register-level simulated AZD-KD in its own process
(`rcs drive sim`). Positions are read back through `rcs drive status`, so every figure is what
the driver's registers say."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from processes import ENV, ROOT, rcs

STEP_MM = 6.0 / 1000  # one motor step of the EAS4 (6 mm lead, 1000 steps a turn)


@pytest.fixture
def link(tmp_path: Path) -> Iterator[str]:
    """The simulated drivers (ids 1 and 2), an ideal plant (sigma 0), 20x simulated time."""
    path = tmp_path / "ttyAZD"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tools",
            "drive",
            "sim",
            "--link",
            str(path),
            "--sigma-mm",
            "0",
            "--time-scale",
            "20",
            "--log-level",
            "warning",
        ],
        env=ENV,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()  # printed once the pty and the server are up
    assert "simulated AZD-KD" in line, line
    assert path.exists()
    yield str(path)
    proc.terminate()
    proc.wait(10)


def drive(link: str, *args: str) -> subprocess.CompletedProcess[str]:
    return rcs("drive", *args, "--device", link, "--parity", "N")


def state(link: str, axis: str = "translation") -> dict:
    out = drive(link, "status", "--axis", axis, "--json")
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_jog_reaches_the_position_and_says_so(link: str) -> None:
    assert state(link)["feedback_mu"] == pytest.approx(15.0, abs=STEP_MM)
    out = drive(link, "jog", "translation", "10", "--speed", "40")
    assert out.returncode == 0, out.stderr
    first = out.stdout.splitlines()[0]
    assert first.startswith("translation (id 1): jogged +10.000 mm at 40 mm/s: 15.000 → 25.00")
    s = state(link)
    assert s["feedback_mu"] == pytest.approx(25.0, abs=STEP_MM)
    assert s["command_mu"] == pytest.approx(25.0, abs=STEP_MM) and s["in_pos"]
    out = drive(link, "jog", "rotation", "-90", "--speed-deg-s", "360", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["feedback_mu"] == pytest.approx(-90.0, abs=0.4)
    assert state(link, "rotation")["feedback_mu"] == pytest.approx(-90.0, abs=0.4)
    assert state(link)["feedback_mu"] == pytest.approx(25.0, abs=STEP_MM)  # untouched
    # the spellings of `rcs jog` / `rcs zero`: AXIS positional, --speed-mm-s
    out = drive(link, "status", "rotation", "--json")
    assert json.loads(out.stdout)["feedback_mu"] == pytest.approx(-90.0, abs=0.4)
    assert drive(link, "jog", "translation", "1", "--speed-mm-s", "40").returncode == 0
    out = drive(link, "status", "rotation", "--axis", "translation")
    assert out.returncode == 1 and "disagree" in out.stderr and out.stderr.count("\n") == 1


def test_jogs_beyond_the_soft_limits_are_refused_and_nothing_moves(link: str) -> None:
    for args in (["-1"], ["121"], ["30", "--set", "translation.max_mm=40"]):
        out = drive(link, "jog", "translation", *args)
        assert out.returncode == 1, (args, out.stdout)
        assert out.stderr.count("\n") == 1 and "refused" in out.stderr
        assert "outside the soft limits" in out.stderr and "nothing moved" in out.stderr
    assert state(link)["feedback_mu"] == pytest.approx(15.0, abs=STEP_MM)
    out = drive(link, "jog", "translation", "5", "--speed", "80")  # above max_speed_mm_s 50
    assert out.returncode == 2 and "at most the configured max speed 50" in out.stderr
    # the soft limits come from the slave's configuration file as well
    cfg = Path(link).with_name("slave.toml")
    cfg.write_text("[translation]\nmin_mm = 10.0\nmax_mm = 20.0\n")
    out = rcs(
        "drive", "jog", "translation", "6", "--config", str(cfg), "--device", link, "--parity", "N"
    )
    assert out.returncode == 1 and "[10, 20] mm" in out.stderr
    assert state(link)["feedback_mu"] == pytest.approx(15.0, abs=STEP_MM)


def test_zero_sets_the_reference_and_home_returns_to_it(link: str) -> None:
    out = drive(link, "home")  # home is coordinate 0, outside [15, 135]
    assert out.returncode == 1 and "home is at 0.000 mm" in out.stderr
    assert drive(link, "jog", "translation", "7", "--speed", "40").returncode == 0
    out = drive(link, "zero", "--at", "20")
    assert out.returncode == 0, out.stderr
    assert "position preset: was 22.002 mm, now 19.998 mm" in out.stdout
    assert state(link)["feedback_mu"] == pytest.approx(20.0, abs=STEP_MM)
    assert drive(link, "jog", "translation", "30", "--speed", "40").returncode == 0
    assert state(link)["feedback_mu"] == pytest.approx(50.0, abs=STEP_MM)
    out = drive(link, "home")
    assert out.returncode == 0, out.stderr
    assert "returned home: 49.998 → 19.998 mm" in out.stdout
    s = state(link)
    assert s["feedback_mu"] == pytest.approx(20.0, abs=STEP_MM) and s["ready"]
    # a reference set in the wrong place makes the soft limits lie: the driver's own
    # overtravel at the stroke's end (150 mm from the start) still stops the carriage
    assert drive(link, "jog", "translation", "20", "--speed", "40").returncode == 0
    assert drive(link, "zero", "--at", "15").returncode == 0  # 42 mm from the start
    out = drive(link, "jog", "translation", "110", "--speed", "50")  # to 125: 2 mm too far
    assert out.returncode == 1 and "DRIVE_ALARM" in out.stderr and "0x66" in out.stderr
    out = drive(link, "reset")
    assert out.returncode == 0
    assert out.stdout.startswith("translation (id 1): alarm 0x66 (hardware overtravel) cleared")
    out = drive(link, "stop")
    assert out.stdout.startswith("translation (id 1): STOP pulsed (the axis was idle); now at")


def test_no_device_and_no_real_drive_in_the_configuration_is_one_line() -> None:
    out = rcs("drive", "status")
    assert out.returncode == 2 and out.stderr.count("\n") == 1
    assert "no serial device: give --device DEV" in out.stderr
    out = rcs("drive", "status", "--device", "/nonexistent/tty", "--timeout-s", "0.05")
    assert out.returncode == 1 and out.stderr.count("\n") == 1, out.stderr
    assert "DRIVE_NOT_READY: cannot open /nonexistent/tty" in out.stderr


def test_refused_while_the_slave_daemon_owns_the_real_bus(tmp_path: Path) -> None:
    """With the real robot's configuration, a listening slave means the bus is taken."""
    import socket

    with socket.create_server(("127.0.0.1", 0)) as listening:
        port = listening.getsockname()[1]
        cfg = tmp_path / "slave.toml"
        cfg.write_text(
            f'[link]\nport = {port}\n[drive]\nbackend = "azd_kd"\n'
            f'port = "{tmp_path}/tty"\n[clamp]\nbackend = "none"\n'
        )
        out = rcs("drive", "jog", "translation", "1", "--config", str(cfg))
    assert out.returncode == 1 and out.stderr.count("\n") == 1
    assert f"a slave daemon is running (127.0.0.1:{port} answers)" in out.stderr
