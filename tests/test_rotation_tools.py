"""The technician's tools on the rotation axis, through a running slave daemon: `rcs jog rotation`
moves the rotation only (its own soft and speed limits, no clamp interlock), `rcs zero`/`rcs home
rotation` set and find its reference, and `rcs watch` shows both axes' models, following errors
and compensation warnings."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest
from processes import rcs
from rich.console import Console

from firmware_shims.world.plant import belt_rotation_path
from protocol.messages import Clamp, ClampAck, HeartbeatAck, Status
from tools.chaos.harness import Harness
from tools.chaos.scenarios import _slave_sets, status
from tools.client import ScriptedMaster, Target
from tools.watch.view import Seen, frame

pytestmark = pytest.mark.timeout(120)


def one_line(out: str) -> bool:
    return out.count("\n") == 1 and "Traceback" not in out


def set_clamp(port: int, closed: bool) -> None:
    """Open or close the tool clamp as the master's lever does (a Clamp action)."""

    async def go() -> None:
        async with ScriptedMaster(Target(host="127.0.0.1", port=port)) as master:
            master.send_bytes(master.session.send_action(Clamp(closed=closed)))
            while not isinstance(await master.receive((ClampAck, HeartbeatAck), 10.0), ClampAck):
                pass

    asyncio.run(go())


def test_jog_rotation_moves_the_rotation_only_within_its_limits(tmp_path: Path) -> None:
    with Harness(tmp_path) as h:
        # a slave allowing rotation steps of 20° at most (its HelloAck says so): the jog steps
        # at 20°, none refused (a slave that does not say: tests/test_rotation_limits.py)
        _, port = h.slave(
            _slave_sets("rotation.max_deg=100.0", "rotation.max_step_deg=20.0", time_scale=20.0)
        )
        p = str(port)
        before = status(port)
        out = rcs("jog", "rotation", "60", "--port", p)
        assert out.returncode == 0, out.stderr
        after = status(port)
        assert after["rotation_deg"] - before["rotation_deg"] == pytest.approx(60.0, abs=0.7)
        assert after["translation_mm"] == before["translation_mm"]  # the carriage stayed
        assert out.stdout.startswith("jogged rotation +60.000 deg at 30 deg/s: ")
        assert f"→ {after['rotation_deg']:.3f} deg" in out.stdout
        assert after["steps_rejected"] == before["steps_rejected"]
        assert after["steps_done"] - before["steps_done"] >= 3  # 60° in steps of 20°
        # several steps, back past the start
        out = rcs("jog", "rotation", "-130", "--speed-deg-s", "90", "--port", p, "--json")
        assert out.returncode == 0, out.stderr
        moved = json.loads(out.stdout)
        assert moved["to_deg"] == pytest.approx(after["rotation_deg"] - 130.0, abs=0.7)
        assert status(port)["translation_mm"] == before["translation_mm"]
        # past the rotation's soft limit (max 100°): refused before anything moves, in one line
        out = rcs("jog", "rotation", "175", "--port", p)
        assert out.returncode == 1 and one_line(out.stderr), out.stderr
        assert "is outside the soft limits [-3600, 100] deg; nothing moved" in out.stderr
        at = status(port)["rotation_deg"]
        assert at == pytest.approx(moved["to_deg"], abs=1e-9)
        # above the rotation's speed limit (360°/s): refused, nothing moved, the option named
        out = rcs("jog", "rotation", "10", "--speed-deg-s", "1000", "--port", p)
        assert out.returncode == 1 and "SPEED_OUT_OF_RANGE" in out.stderr, out.stderr
        assert "--speed-deg-s" in out.stderr and one_line(out.stderr)
        assert status(port)["rotation_deg"] == at
        # the clamp interlock is the translation's: with the clamp open the tool still rotates
        set_clamp(port, closed=False)
        assert status(port)["clamp_closed"] is False
        out = rcs("jog", "translation", "1", "--port", p)
        assert out.returncode == 1 and "CLAMP_OPEN" in out.stderr, out.stderr
        out = rcs("jog", "rotation", "-5", "--port", p)
        assert out.returncode == 0, out.stderr
        assert status(port)["rotation_deg"] == pytest.approx(at - 5.0, abs=0.7)
        assert status(port)["translation_mm"] == before["translation_mm"]
        set_clamp(port, closed=True)


def test_zero_home_and_watch_the_rotation(tmp_path: Path) -> None:
    """`rcs zero rotation --at` makes the pulley's present angle the reference, a rotation jog
    turns away from it and `rcs home rotation` brings it back, the carriage untouched; `rcs
    watch --once` names the rotation's model (the example belt's plant inverted, on an ideal
    robot: it over-corrects a little) beside the translation's, with both axes' following
    errors and the combined-step count."""
    sock = tmp_path / "slave.sock"
    with Harness(tmp_path) as h:
        _, port = h.slave(
            _slave_sets(
                f'link.admin_socket="{sock}"',
                'compensation.rotation.kind="model"',
                f'compensation.rotation.plant_file="{belt_rotation_path()}"',
                time_scale=20.0,
            )
        )
        translation_mm = status(port)["translation_mm"]
        out = rcs("zero", "rotation", "--at", "10", "--socket", str(sock))
        assert out.returncode == 0, out.stderr
        zeroed = status(port)["rotation_deg"]
        assert zeroed == pytest.approx(10.0, abs=0.36)  # to a motor step (0.36°)
        assert f"zeroed rotation: the position that read 0.000 deg now reads {zeroed:.3f} deg" in (
            out.stdout
        )
        assert rcs("jog", "rotation", "30", "--port", str(port)).returncode == 0
        assert status(port)["rotation_deg"] == pytest.approx(zeroed + 30.0, abs=0.7)
        out = rcs("home", "rotation", "--socket", str(sock))
        assert out.returncode == 0, out.stderr
        assert out.stdout.startswith("homed rotation: ") and "deg (measured" in out.stdout
        assert status(port)["rotation_deg"] == pytest.approx(zeroed, abs=0.36)
        assert status(port)["translation_mm"] == translation_mm
        first = json.loads(rcs("status", "--json", "--port", str(port)).stdout)
        rotation_model = first["extra"]["compensation"]["rotation"]["active"]
        assert rotation_model.startswith("plant-"), rotation_model
        motion = first["extra"]["motion"]
        assert motion["combined_done"] == 0 and set(motion) == {
            "following_error_mm",
            "following_error_deg",
            "combined_done",
        }
        text = rcs("status", "--port", str(port)).stdout
        assert f"rotation {motion['following_error_deg']:.3f} deg   (measured − commanded)" in text
        assert f"model        {first['model_id']}   rotation {rotation_model}" in text
        # no master running: --once draws the frame all the same and exits 1
        out = rcs("watch", "--once", "--slave-port", str(port), "--master-port", "9", COLUMNS="200")
        assert out.returncode == 1, out.stderr
        assert f"translation {first['model_id']}   rotation {rotation_model}" in out.stdout
        assert "following error" in out.stdout and "(0 combined)" in out.stdout


def test_watch_warns_of_each_axis_whose_model_does_not_fit() -> None:
    """The rotation's compensation watch saying no_fit: `rcs watch` warns, in degrees, with the
    rotation's calibration command; the translation's that fits is not warned about."""
    extra = {
        "compensation": {
            "active": "gru-1",
            "watch": {"state": "fits", "mean_residual_mm": 0.01, "threshold_mm": 0.05},
            "rotation": {
                "active": "plant-2",
                "watch": {
                    "axis": "rotation",
                    "state": "no_fit",
                    "mean_residual_deg": 1.2,
                    "threshold_deg": 0.19,
                    "bounded_fraction": 0.5,
                },
            },
        },
        "motion": {"following_error_mm": 0.0012, "following_error_deg": -0.25, "combined_done": 7},
    }
    slave = Seen("127.0.0.1:5710")
    slave.update(
        Status(
            translation_mm=20.0, rotation_deg=3.0, model_id="gru-1", extra_json=json.dumps(extra)
        )
    )
    console = Console(record=True, width=220)
    console.print(frame(slave, Seen("127.0.0.1:5711"), 0.2, live=False))
    text = console.export_text()
    assert "translation gru-1   rotation plant-2" in text
    assert "the rotation model does not fit this robot: measured − predicted 1.2 deg" in text
    assert "`rcs calibrate --axis rotation`" in text
    assert "the translation model does not fit" not in text
    assert "0.0012 mm" in text and "-0.250 deg" in text and "(7 combined)" in text
