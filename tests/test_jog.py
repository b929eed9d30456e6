"""`rcs jog` through a running slave daemon, as a technician uses it: the carriage moves and
the command says where it ended; a jog past the soft limits is refused and nothing moves; a jog
while a master is in control is refused."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from processes import rcs

from tools.chaos.harness import Harness
from tools.chaos.scenarios import _master_sets, _slave_sets, status

pytestmark = pytest.mark.timeout(120)


def test_jog_moves_the_carriage_through_the_slave_within_its_limits(tmp_path: Path) -> None:
    with Harness(tmp_path) as h:
        _, port = h.slave(_slave_sets(time_scale=20.0))
        start = status(port)["translation_mm"]
        out = rcs("jog", "translation", "12.5", "--port", str(port))
        assert out.returncode == 0, out.stderr
        end = status(port)["translation_mm"]
        assert end - start == pytest.approx(12.5, abs=0.05)
        assert f"→ {end:.3f} mm" in out.stdout
        # past the soft limits: refused before anything moves
        out = rcs("jog", "translation", "500", "--port", str(port))
        assert out.returncode == 1 and "outside the soft limits" in out.stderr
        assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
        assert status(port)["translation_mm"] == end
        out = rcs("jog", "translation", "1e308", "--port", str(port))  # one short line
        assert out.returncode == 1 and out.stderr.count("\n") == 1 and len(out.stderr) < 200
        # while a master is in control: refused
        master = h.master(
            _master_sets(
                port,
                tmp_path / "m.csv",
                distance_mm=60.0,
                step_mm=1.0,
                velocity_mm_s=1.0,
                time_scale=1.0,
            )  # a minute long
        )
        for _ in range(200):
            if status(port)["master_connected"]:
                break
            time.sleep(0.05)
        out = rcs("jog", "translation", "1", "--port", str(port))
        assert out.returncode == 1 and "a master is in control" in out.stderr, out.stderr
        assert "end that master" in out.stderr  # a Stop would latch STOPPED and free nothing
        master.stop()


def test_zero_and_home_through_the_slave_on_the_admin_socket(tmp_path: Path) -> None:
    """`rcs zero` makes the carriage's present position the reference, a jog moves away, and
    `rcs home` brings it back there — all through the running slave, on its admin socket (the
    register-level AZD-KD simulator behind it, ZHOME and P-PRESET)."""
    sock = tmp_path / "slave.sock"
    with Harness(tmp_path) as h:
        # an ideal carriage (sigma 0): it lands where the drive is told, as a closed-loop AZ does
        _, port = h.slave(
            _slave_sets(f'link.admin_socket="{sock}"', "drive.sigma_mm=0.0", time_scale=20.0)
        )
        before = status(port)["translation_mm"]
        out = rcs("zero", "translation", "--at", "20", "--socket", str(sock))
        assert out.returncode == 0, out.stderr
        assert f"read {before:.3f} mm now reads" in out.stdout  # 20 mm to a motor step
        assert status(port)["translation_mm"] == pytest.approx(20.0, abs=0.01)
        assert rcs("jog", "translation", "7", "--port", str(port)).returncode == 0
        assert status(port)["translation_mm"] == pytest.approx(27.0, abs=0.05)
        out = rcs("home", "translation", "--socket", str(sock))
        assert out.returncode == 0, out.stderr
        assert status(port)["translation_mm"] == pytest.approx(20.0, abs=0.01)
        # the admin role is needed: plaintext TCP cannot home the robot
        out = rcs("home", "translation", "--port", str(port))
        assert out.returncode == 1 and "admin" in out.stderr and "Traceback" not in out.stderr
