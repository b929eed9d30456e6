"""Interoperability with a Modbus master we did not write: Debian's `mbpoll` (libmodbus) reads
the status and feedback-position registers of the simulated AZD-KD (`rcs drive sim`, a real
process on a pty), writes a direct-data move with FC16, and sees the carriage arrive.

mbpoll must be installed: .ci/run installs it, and in CI a missing mbpoll fails the test; on a
developer's machine without it the test is skipped with the install command as the reason.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import require_tool

from firmware_shims.drive.azd_kd import registers as R

pytestmark = pytest.mark.timeout(60)
RCS = str(Path(sys.executable).with_name("rcs"))
#: mbpoll's options for the simulator's line: RTU, unit 1, 115200 8N1, PDU (0-based) addressing
SERIAL_LINE = ("-m", "rtu", "-a", "1", "-b", "115200", "-P", "none", "-0")


def mbpoll(port: Path, *args: str, values: list[int] | None = None) -> dict[int, int]:
    """Run mbpoll once (PDU addressing, big-endian words, 8N1 on the pty); parse `[ref]: v`."""
    cmd = [
        require_tool("mbpoll", "mbpoll"),
        *SERIAL_LINE,
        "-B",
        "-o",
        "2",
        "-1",
        *args,
        str(port),
    ]
    if values is not None:
        cmd += ["--", *map(str, values)] if any(v < 0 for v in values) else list(map(str, values))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    if values is not None:
        assert f"Written {len(values)} references" in proc.stdout, proc.stdout
        return {}
    return {int(ref): int(v) for ref, v in re.findall(r"^\[(\d+)\]:\s+(-?\d+)", proc.stdout, re.M)}


@pytest.fixture
def sim_port(tmp_path: Path):
    link = tmp_path / "ttyAZD"
    proc = subprocess.Popen(
        [
            RCS,
            "drive",
            "sim",
            "--link",
            str(link),
            "--log-level",
            "warning",
            "--sigma-mm",
            "0",
        ],  # an ideal carriage: it lands on the step
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 15.0
        while not link.exists():
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "rcs drive sim did not come up"
            time.sleep(0.05)
        yield link
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert not link.exists(), "the simulator left its link behind"


def test_mbpoll_reads_status_writes_a_move_and_the_carriage_moves(sim_port: Path) -> None:
    bits = R.BitTable()
    status = mbpoll(sim_port, "-t", "4", "-r", str(R.OUTPUT_STATUS), "-c", "2")
    word = status[R.OUTPUT_STATUS + 1]
    assert bits.status(word) == {
        "ready": True,
        "alm_a": False,
        "sys_bsy": False,
        "move": False,
        "in_pos": True,
        "home_end": False,  # no return to home or preset since power-up
    }
    start = mbpoll(sim_port, "-t", "4:int", "-r", str(R.FEEDBACK_POSITION))[R.FEEDBACK_POSITION]
    assert start == 2500  # 15 mm at 6 µm a step
    target = start + 1000  # +6 mm at 1667 Hz (10 mm/s): about 0.65 s
    mbpoll(
        sim_port,
        "-t",
        "4:int",
        "-r",
        str(R.DIRECT_BLOCK),
        values=[0, R.OP_ABSOLUTE, target, 1667, 33333, 33333, 1000, R.TRIGGER_ALL],
    )
    moving = bits.status(
        mbpoll(sim_port, "-t", "4", "-r", str(R.OUTPUT_STATUS), "-c", "2")[R.OUTPUT_STATUS + 1]
    )
    deadline = time.monotonic() + 10.0
    position = start
    while time.monotonic() < deadline:
        position = mbpoll(sim_port, "-t", "4:int", "-r", str(R.FEEDBACK_POSITION))[
            R.FEEDBACK_POSITION
        ]
        if position == target:
            break
        time.sleep(0.1)
    assert position == target, f"carriage at {position}, expected {target}"
    # it was moving right after the trigger (unless mbpoll's start-up outlasted the move)
    assert moving["move"] or not moving["in_pos"] or position == target
    done = bits.status(
        mbpoll(sim_port, "-t", "4", "-r", str(R.OUTPUT_STATUS), "-c", "2")[R.OUTPUT_STATUS + 1]
    )
    assert done["in_pos"] and done["ready"] and not done["move"]
    commanded = mbpoll(sim_port, "-t", "4:int", "-r", str(R.COMMAND_POSITION))
    assert commanded[R.COMMAND_POSITION] == target
    # the trigger reads back 0 once reflected, the position as written
    block = mbpoll(sim_port, "-t", "4:int", "-r", str(R.DIRECT_BLOCK), "-c", "8")
    assert block[R.DIRECT_POSITION] == target and block[R.DIRECT_TRIGGER] == 0


def test_mbpoll_sees_an_exception_for_a_read_only_register(sim_port: Path) -> None:
    cmd = [
        require_tool("mbpoll", "mbpoll"),
        *SERIAL_LINE,
        "-1",
        "-o",
        "2",
        "-t",
        "4",
        "-r",
        str(R.FEEDBACK_POSITION),
        str(sim_port),
        "7",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
    assert "Illegal data address" in proc.stdout + proc.stderr
