"""Every start-up failure of `rcs-slave` and `rcs-master` is one clear line on stderr naming what
failed and where (file, key, device, port), with a non-zero exit, and never a traceback: a table
of bad inputs, each run as systemd would run the daemon, in a real process."""

from __future__ import annotations

import socket
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(60)
LOOP = ["--set", "link.plaintext=true", "--set", "link.port=0"]

Case = Callable[[Path], tuple[list[str], str]]  # tmp -> (argv after the program, expected text)


def _file(tmp: Path, name: str, content: str | bytes) -> Path:
    p = tmp / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode())
    return p


def _config_file(content: str | bytes, expected: str) -> Case:
    """The case of a daemon started on a config file `a.toml` holding `content`."""
    return lambda t: (["--config", str(_file(t, "a.toml", content))], expected)


def _busy_port(tmp: Path) -> tuple[list[str], str]:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    _busy_port.sock = s  # type: ignore[attr-defined]  # held open for the test
    port = s.getsockname()[1]
    return ["--set", "link.plaintext=true", "--set", f"link.port={port}"], f"127.0.0.1:{port}"


def _tls(tmp: Path, **broken: str) -> list[str]:
    files = {
        "cert_file": str(tmp / "cert.pem"),
        "key_file": str(tmp / "key.pem"),
        "ca_file": str(tmp / "ca.pem"),
        **broken,
    }
    out = ["--set", "link.port=0"]
    for key, value in files.items():
        out += ["--set", f'link.tls.{key}="{value}"']
    return [*out, "--set", 'link.tls.peer_name="rcs-master"']


SLAVE: dict[str, Case] = {
    "broken TOML": _config_file("[link\nport = 1", "not valid TOML"),
    "wrong type": _config_file('[link]\nport = "x"\n', "link.port"),
    "unknown key": _config_file("[link]\nprot = 1\n", "link.prot"),
    "unknown section": _config_file("[lnk]\nport = 1\n", "lnk"),
    "non-UTF-8 file": _config_file(b"port = \xff\xfe\n", "not a UTF-8 text file"),
    "missing config file": lambda t: (["--config", str(t / "absent.toml")], "absent.toml"),
    "config is a folder": lambda t: (["--config", str(t)], str(t)),
    "override without =": lambda t: (["--set", "link.port"], "expected key=value"),
    "override of an unknown key": lambda t: ([*LOOP, "--set", "drive.nope=1"], "drive"),
    "unknown backend": lambda t: ([*LOOP, "--set", 'drive.backend="bogus"'], "bogus"),
    "limits out of order": lambda t: ([*LOOP, "--set", "translation.min_mm=200"], "translation"),
    "no TLS, no loopback mode": lambda t: (["--set", "link.port=0"], "link.plaintext"),
    "plaintext off loopback": lambda t: (
        ["--set", "link.plaintext=true", "--set", 'link.host="0.0.0.0"', "--set", "link.port=0"],
        "0.0.0.0",
    ),
    "missing TLS files": lambda t: (_tls(t), "link.tls.cert_file"),
    "TLS files not PEM": lambda t: (
        _tls(
            t,
            cert_file=str(_file(t, "c.pem", "junk")),
            key_file=str(_file(t, "k.pem", "x")),
            ca_file=str(_file(t, "ca.pem", "junk")),
        ),
        "link.tls",
    ),
    "missing model file": lambda t: (
        [*LOOP, "--set", f'compensation.model_file="{t}/m.onnx"'],
        "m.onnx",
    ),
    "corrupt model file": lambda t: (
        [*LOOP, "--set", f'compensation.model_file="{_file(t, "m.onnx", b"not onnx")}"'],
        "m.onnx",
    ),
    "missing plant file": lambda t: ([*LOOP, "--set", f'drive.plant_file="{t}/p.json"'], "p.json"),
    "corrupt plant file": lambda t: (
        [*LOOP, "--set", f'drive.plant_file="{_file(t, "p.json", "{not json")}"'],
        "p.json",
    ),
    "missing serial device": lambda t: (
        [
            *LOOP,
            "--set",
            'drive.backend="azd_kd"',
            "--set",
            'drive.port="/dev/ttyNOPE"',
            "--set",
            'clamp.backend="none"',
        ],
        "/dev/ttyNOPE",
    ),
    "port in use": _busy_port,
    "admin socket where none can be": lambda t: (
        [*LOOP, "--set", f'link.admin_socket="{t}/no/such/dir/slave.sock"'],
        "admin_socket",
    ),
}

MASTER: dict[str, Case] = {
    "broken TOML": lambda t: (["--config", str(_file(t, "m.toml", "[[["))], "not valid TOML"),
    "unknown key": lambda t: ([*LOOP, "--set", "reconnect.bogus=1"], "reconnect.bogus"),
    "no TLS, no loopback mode": lambda t: (["--set", "link.port=1"], "link.plaintext"),
    "missing TLS files": lambda t: (_tls(t), "link.tls.cert_file"),
    "non-UTF-8 file": lambda t: (["--config", str(_file(t, "m.toml", b"\xff"))], "UTF-8"),
}


def _run(module: str, argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", module, *argv],
        capture_output=True,
        text=True,
        timeout=45,
        stdin=subprocess.DEVNULL,
    )


def _check(prog: str, out: subprocess.CompletedProcess[str], expected: str) -> None:
    assert out.returncode != 0, out.stderr
    assert "Traceback" not in out.stderr and "Traceback" not in out.stdout, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.startswith(f"{prog}:")]
    assert len(lines) == 1, out.stderr  # one line for the person, beside the JSON log lines
    assert expected in out.stderr, (expected, out.stderr)


@pytest.mark.parametrize("case", SLAVE)
def test_rcs_slave_start_up_failure_is_one_line(tmp_path: Path, case: str) -> None:
    argv, expected = SLAVE[case](tmp_path)
    _check("rcs-slave", _run("slave_daemon", argv), expected)


@pytest.mark.parametrize("case", MASTER)
def test_rcs_master_start_up_failure_is_one_line(tmp_path: Path, case: str) -> None:
    argv, expected = MASTER[case](tmp_path)
    _check("rcs-master", _run("master_daemon", argv), expected)
