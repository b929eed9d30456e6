"""The example configurations shipped for the Pis validate against the daemons' models."""

from __future__ import annotations

from pathlib import Path

from firmware_shims.daemon.config import load_config
from master_daemon.config import MasterConfig
from slave_daemon.config import SlaveConfig

SYSTEMD = Path(__file__).resolve().parents[1] / "systemd"


def test_slave_example_is_valid_and_real() -> None:
    cfg = load_config(SlaveConfig, SYSTEMD / "slave.example.toml")
    assert cfg.drive.backend == "azd_kd" and cfg.drive.parity == "E"
    assert cfg.link.tls is not None and cfg.link.tls.peer_name == "rcs-master"
    assert cfg.force.backend == "serial"


def test_master_example_is_valid_and_real() -> None:
    cfg = load_config(MasterConfig, SYSTEMD / "master.example.toml")
    assert cfg.motion.backend == "hardware"
    assert cfg.link.tls is not None and cfg.link.tls.peer_name == "rcs-slave"
    assert cfg.translation.speed_limit_mu_s == 16.0


def test_a_partial_drive_axis_section_keeps_that_axis_defaults() -> None:
    """The example's `[drive.rotation]` names only the device id: the rotation axis keeps its
    own mechanics (360° a turn, its rates), not the generic axis' 6 mm lead."""
    config = load_config(SlaveConfig, SYSTEMD / "slave.example.toml")
    rotation, translation = config.drive.rotation, config.drive.translation  # type: ignore[union-attr]
    assert rotation.device_id == 2 and rotation.lead_mu == 360.0 and rotation.tolerance_mu == 10.0
    assert translation.device_id == 1 and translation.lead_mu == 6.0
    over = load_config(SlaveConfig, None, ["drive.rotation.gear=2.0"])
    assert over.drive.rotation.lead_mu == 360.0 and over.drive.rotation.gear == 2.0  # type: ignore[union-attr]
