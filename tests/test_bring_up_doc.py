"""Every `rcs` command in docs/bring-up.md's code blocks, run against the simulators: paths
under /etc/rcs become a scratch folder (the example configurations for /etc/rcs/*.toml), `rcs
drive` talks to `rcs drive sim` on a pty, the daemon commands to a slave daemon with simulated
boundaries. `rcs calibrate` is parsed, not run (a run costs half a minute; `tests/test_calibrate*`
run it). Also: the README's slave example listens on the slave's port, not the master's."""

from __future__ import annotations

import os
import re
import shlex
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_shims.daemon.config import LinkConfig
from master_daemon.status_server import StatusEndpointConfig
from tools.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "bring-up.md"
pytestmark = pytest.mark.timeout(120)


def doc_commands() -> list[list[str]]:
    blocks = re.findall(r"```sh\n(.*?)```", DOC.read_text(), flags=re.S)
    lines = [line.strip() for block in blocks for line in block.splitlines()]
    return [shlex.split(line)[1:] for line in lines if line.startswith("rcs ")]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rcs(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out + out.err


def test_every_command_of_the_bring_up_guide_runs_against_the_simulators(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("RCS_CONFIG_DIR", "")
    commands = doc_commands()
    by_kind = {k: [c for c in commands if c[0] == k] for k in ("certs", "config", "drive")}
    daemon = [c for c in commands if c[0] in ("status", "jog", "home", "zero", "stop", "reset")]
    calibrate = [c for c in commands if c[0] == "calibrate"]
    assert len(commands) == sum(map(len, by_kind.values())) + len(daemon) + len(calibrate)
    assert by_kind["certs"] and by_kind["drive"] and daemon and calibrate  # the guide's parts

    def local(arg: str) -> str:
        for name in ("slave", "master"):
            arg = arg.replace(
                f"/etc/rcs/{name}.toml", str(ROOT / "systemd" / f"{name}.example.toml")
            )
        return arg.replace("/etc/rcs", str(tmp_path / "etc"))

    for argv in by_kind["certs"] + by_kind["config"]:
        code, out = rcs([local(a) for a in argv], capsys)
        assert code == 0, (argv, out)

    link = str(tmp_path / "azd")
    sim = subprocess.Popen(
        [sys.executable, "-m", "tools", "drive", "sim", "--link", link, "--time-scale", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        assert sim.stdout is not None and "simulated AZD-KD" in sim.stdout.readline()
        for argv in by_kind["drive"]:
            code, out = rcs([*argv, "--device", link, "--parity", "N"], capsys)
            assert code == 0, (argv, out)
    finally:
        sim.terminate()
        sim.wait(10)

    port = free_port()
    cfg = tmp_path / "slave.toml"
    cfg.write_text(
        'time_scale = 20.0\n[link]\nhost = "127.0.0.1"\n'
        f'port = {port}\nplaintext = true\nadmin_socket = "{tmp_path / "slave.sock"}"\n'
        '[force]\nbackend = "sim"\n[drive]\ntimeout_s = 0.5\n'
    )
    ready = tmp_path / "ready"
    slave = subprocess.Popen(
        [sys.executable, "-m", "slave_daemon", "--config", str(cfg), "--ready-file", str(ready)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT), "RCS_CONFIG_DIR": ""},
    )
    try:
        deadline = time.monotonic() + 30
        while not ready.exists():
            assert slave.poll() is None and time.monotonic() < deadline, "slave did not start"
            time.sleep(0.05)
        for argv in daemon:
            code, out = rcs([*argv, "--config", str(cfg)], capsys)
            assert code == 0, (argv, out)
    finally:
        slave.terminate()
        slave.wait(10)

    parser = build_parser()
    for argv in calibrate:
        args = parser.parse_args([*argv, "--config", str(cfg)])
        assert args.func is not None


def test_the_readme_slave_example_listens_on_the_slaves_port() -> None:
    readme = (ROOT / "README.md").read_text()
    ports = [int(p) for p in re.findall(r"rcs-slave [^`]*link\.port=(\d+)", readme)]
    assert ports, "the README's rcs-slave example is gone"
    assert all(p == LinkConfig().port for p in ports)
    assert all(p != StatusEndpointConfig().port for p in ports)
