"""`rcs config check` / `rcs config show` as a technician runs them (a real `rcs` process), and
the default configuration directory the daemons and `rcs` read (`$RCS_CONFIG_DIR`)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import processes

ROOT = Path(__file__).resolve().parents[1]
SYSTEMD = ROOT / "systemd"


def rcs(*args: str, config_dir: Path | str = "") -> subprocess.CompletedProcess[str]:
    return processes.rcs(*args, RCS_CONFIG_DIR=str(config_dir))


def test_check_accepts_the_shipped_examples_and_names_real_backends() -> None:
    out = rcs("config", "check", str(SYSTEMD / "slave.example.toml"))
    assert out.returncode == 0, out.stderr
    assert "a valid slave configuration" in out.stdout
    lines = {line.split()[0]: line.split()[-1] for line in out.stdout.splitlines()[1:4]}
    assert lines == {"drive": "real", "clamp": "real", "force": "real"}
    assert "link.tls.cert_file" in out.stdout  # named, not on this machine: a note
    out = rcs("config", "check", str(SYSTEMD / "master.example.toml"))
    assert out.returncode == 0, out.stderr
    assert "a valid master configuration" in out.stdout and "motion  hardware" in out.stdout


def test_check_names_each_bad_field_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "slave.toml"
    bad.write_text(
        '[drive]\nbackend = "azd_kd"\nbaudrate = 7\n[clamp]\nbackend = "gpio"\n[link]\nportt = 3\n'
    )
    out = rcs("config", "check", str(bad))
    assert out.returncode == 1 and out.stdout == ""
    lines = out.stderr.splitlines()
    assert len(lines) == 2 and "Traceback" not in out.stderr
    assert any("link.portt: Extra inputs are not permitted" in x for x in lines)
    assert any("baudrate: Input should be greater than or equal to 1200" in x for x in lines)
    assert all(x.startswith(f"rcs config check: {bad}: ") for x in lines)


def test_check_refuses_a_simulated_clamp_on_a_real_robot_and_bad_toml(tmp_path: Path) -> None:
    bad = tmp_path / "slave.toml"
    bad.write_text('[drive]\nbackend = "azd_kd"\n')
    out = rcs("config", "check", str(bad))
    assert out.returncode == 1
    assert 'backend "sim" is simulated but the drives are real' in out.stderr
    bad.write_text("[drive\n")
    out = rcs("config", "check", str(bad))
    assert out.returncode == 1 and "not valid TOML" in out.stderr
    assert len(out.stderr.splitlines()) == 1
    out = rcs("config", "check", str(tmp_path / "missing.toml"))
    assert out.returncode == 1 and "No such file" in out.stderr


def test_show_reports_every_setting_with_its_source(tmp_path: Path) -> None:
    cfg = tmp_path / "slave.toml"
    cfg.write_text('time_scale = 2.0\n[force]\nbackend = "sim"\n')
    out = rcs("config", "show", "--config", str(cfg), "--set", "translation.max_mu=120", "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    s = data["settings"]
    assert s["time_scale"] == {"value": 2.0, "source": "file"}
    assert s["translation.max_mu"] == {"value": 120, "source": "--set"}
    assert s["translation.min_mu"] == {"value": 15.0, "source": "default"}
    assert data["backends"]["force"]["simulated"] is True
    assert data["backends"]["drive"] == {
        "backend": "azd_kd_sim",
        "simulated": True,
        "kind": "SIMULATED",
    }
    human = rcs("config", "show", "--config", str(cfg))
    assert "force   sim           SIMULATED" in human.stdout
    assert "time_scale" in human.stdout and "[file]" in human.stdout


def test_show_labels_values_spelled_in_the_axis_unit_by_their_source(tmp_path: Path) -> None:
    cfg = tmp_path / "slave.toml"
    cfg.write_text("[translation]\nmax_mm = 120.0\nmax_step_mm = 8.0\n")
    out = rcs("config", "show", "--config", str(cfg), "--set", "translation.min_mm=20", "--json")
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)["settings"]
    assert s["translation.max_mu"] == {"value": 120.0, "source": "file"}
    assert s["translation.max_step_mu"] == {"value": 8.0, "source": "file"}
    assert s["translation.min_mu"] == {"value": 20, "source": "--set"}
    assert s["rotation.max_mu"]["source"] == "default"


def test_default_config_directory_is_read_by_rcs_and_the_daemons(tmp_path: Path) -> None:
    (tmp_path / "slave.toml").write_text("[link]\nport = 5799\n[translation]\nmax_mm = 99.0\n")
    out = rcs("config", "show", "--json", config_dir=tmp_path)
    data = json.loads(out.stdout)
    assert data["file"] == str(tmp_path / "slave.toml")
    assert data["settings"]["translation.max_mu"]["value"] == 99.0
    # the slave daemon reads the same default file: a bad value in it stops the daemon
    (tmp_path / "slave.toml").write_text("[translation]\nmax_mm = 1.0\n")
    proc = processes.run_module("slave_daemon", RCS_CONFIG_DIR=str(tmp_path))
    assert proc.returncode == 2
    assert str(tmp_path / "slave.toml") in proc.stderr and "min must be below max" in proc.stderr
