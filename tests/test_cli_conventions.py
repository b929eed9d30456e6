"""The conventions of the whole `rcs` CLI, checked on the real parser and in real processes:
help text and defaults on every option, `--version` everywhere, one line on stderr (never a
traceback) for bad input to every subcommand, a port that is not a slave, a closed stdout,
human text from `rcs status`, and a verdict beside every benchmark target."""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from processes import ENV, ROOT, python

from firmware_shims.daemon.config import package_version
from tools.cli import build_parser, main
from tools.procs import start_slave, stopping


def run(
    *args: str, module: str = "tools", stdout: int | None = subprocess.PIPE, timeout: float = 120
) -> subprocess.CompletedProcess[str]:
    return python("-m", module, *args, stdout=stdout, timeout_s=timeout)


def leaves(
    parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
) -> Iterator[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield path, parser
    for action in subs:
        for name, sub in action.choices.items():
            yield from leaves(sub, (*path, name))


LEAVES = list(leaves(build_parser()))


def test_every_option_has_help_and_help_shows_the_defaults() -> None:
    assert len(LEAVES) >= 20
    for path, parser in LEAVES:
        formatter = parser._get_formatter()
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction | argparse._VersionAction):
                continue
            assert action.help, (path, action.option_strings or action.dest)
            shown = action.default not in (None, False, [], argparse.SUPPRESS)
            if action.option_strings and shown and "default" not in action.help:
                shown_help = formatter._get_help_string(action)  # type: ignore[attr-defined]
                assert "%(default)s" in shown_help, (path, action.option_strings)


def test_version_on_rcs_and_both_daemons() -> None:
    version = package_version()
    for module, prog in (
        ("tools", "rcs"),
        ("slave_daemon", "rcs-slave"),
        ("master_daemon", "rcs-master"),
    ):
        out = run("--version", module=module, timeout=60)
        assert out.returncode == 0 and out.stdout.strip() == f"{prog} {version}", out


def _one_line(out: subprocess.CompletedProcess[str], what: object) -> str:
    assert "Traceback" not in out.stderr, (what, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, (what, out.stderr)
    return lines[0]


def test_a_bad_option_is_a_one_line_usage_error_for_every_subcommand(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Every leaf of the parser, in this process (the parser is pure); the table below runs
    real processes."""
    for path, _ in LEAVES:
        with pytest.raises(SystemExit) as exit_:
            main([*path, "--no-such-option"])
        out = capsys.readouterr()
        assert exit_.value.code == 2 and out.out == "", path
        lines = out.err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in out.err, (path, out.err)
        assert lines[0].startswith(f"rcs {' '.join(path)}: "), lines  # the subcommand, named
        assert "--help" in lines[0]


def test_help_prints_for_every_command_and_group(capsys: pytest.CaptureFixture[str]) -> None:
    """`--help` on every leaf and every group (`rcs bench --help` lists every benchmark's
    description: a "95 % intervals" in one was read as a format and raised)."""
    paths = {tuple(path[:n]) for path, _ in LEAVES for n in range(len(path) + 1)}
    for path in sorted(paths):
        with pytest.raises(SystemExit) as exit_:
            main([*path, "--help"])
        out = capsys.readouterr()
        assert exit_.value.code == 0 and out.out.startswith("usage:"), (path, out.err)


def test_a_bad_option_in_a_real_process() -> None:
    out = run("drive", "jog", "translation", "1", "--no-such-option")
    assert out.returncode == 2 and out.stdout == ""
    assert _one_line(out, "jog") == (
        "rcs drive jog: unrecognized arguments: --no-such-option (see rcs drive jog --help)"
    )


BAD_INPUT = [
    ["analyze", "/nonexistent/steps.csv", "--json-out", "/tmp/unused.json"],
    ["analyze", "steps.csv", "--json", "out.txt"],  # --json takes no value now
    ["bench", "protocol", "-n", "lots"],
    ["config", "check", "/nonexistent/slave.toml"],
    ["config", "show", "--config", "/nonexistent/slave.toml"],
    ["drive", "status", "--device", "/nonexistent/tty", "--timeout-s", "0.05"],
    ["drive", "reset", "--device", "/nonexistent/tty", "--timeout-s", "0.05"],
    ["drive", "stop", "--device", "/nonexistent/tty", "--timeout-s", "0.05"],
    ["drive", "home", "--device", "/nonexistent/tty", "--timeout-s", "0.05"],
    ["drive", "zero", "--device", "/nonexistent/tty", "--timeout-s", "0.05"],
    ["drive", "jog", "translation", "5", "--device", "/nonexistent/tty"],
    ["drive", "jog", "sideways", "5"],
    ["drive", "jog", "translation", "5"],  # no device, no real drive configured
    ["drive", "sim", "--link", "/nonexistent/dir/tty"],
    ["evaluate", "--experiments", "nope"],
    ["loopback", "--runs", "0"],
    ["loopback", "--distance-mm", "-5"],
    ["status", "--port", "1"],
    ["reset", "--port", "1"],
    ["stop", "--port", "1"],
    ["status", "--config", "/nonexistent/master.toml"],
    ["train", "/nonexistent/steps.csv", "--out", "/tmp/unused.onnx"],
]


@pytest.mark.parametrize("args", BAD_INPUT, ids=" ".join)
def test_bad_input_is_one_line_on_stderr(args: list[str]) -> None:
    out = run(*args)
    assert out.returncode in (1, 2), out
    assert _one_line(out, args).startswith(f"rcs {args[0]}")


@pytest.fixture
def not_a_slave() -> Iterator[int]:
    """A TCP server that answers like a web server."""
    srv = socket.create_server(("127.0.0.1", 0))
    stop = threading.Event()

    def serve() -> None:
        srv.settimeout(0.1)
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            with conn:
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    yield srv.getsockname()[1]
    stop.set()
    thread.join(5)
    srv.close()


def test_a_port_that_is_not_a_slave_is_one_line(not_a_slave: int) -> None:
    out = run("status", "--port", str(not_a_slave), timeout=60)
    assert out.returncode == 1
    line = _one_line(out, "status")
    assert f"127.0.0.1:{not_a_slave} is not an RCS slave" in line and "BAD_MAGIC" in line
    for command in ("stop", "reset"):  # these need the admin role: said before connecting
        out = run(command, "--port", str(not_a_slave), timeout=60)
        assert out.returncode == 1
        assert "needs the admin role" in _one_line(out, command)


@pytest.fixture
def slave(tmp_path: Path) -> Iterator[int]:
    sets = ["link.port=0", "link.plaintext=true", 'drive.backend="sim"', 'force.backend="sim"']
    proc, port = start_slave("slave", sets, tmp_path / "slave.jsonl", tmp_path / "port", cwd=ROOT)
    with stopping(proc):
        yield port


def test_status_is_human_text_and_survives_a_closed_stdout(slave: int) -> None:
    out = run("status", "--port", str(slave), timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("state        ready   master connected: no")
    for raw in ("True", "False", "None", "{", "}"):
        assert raw not in out.stdout, (raw, out.stdout)
    assert "clamp        backend sim, closed yes" in out.stdout
    # `rcs status --json | head`: the reader is gone before anything is written
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        closed = run("status", "--port", str(slave), "--json", stdout=write_end, timeout=60)
    finally:
        os.close(write_end)
    assert closed.returncode == 141 and closed.stderr == ""
    data = json.loads(run("status", "--port", str(slave), "--json", timeout=60).stdout)
    assert data["state"] == "ready" and data["extra"]["clamp"]["closed"] is True


def test_status_finds_the_slave_from_the_default_configuration(slave: int, tmp_path: Path) -> None:
    """/etc/rcs/master.toml (here under $RCS_CONFIG_DIR) names the slave: no --port needed."""
    (tmp_path / "master.toml").write_text(
        f'[link]\nhost = "127.0.0.1"\nport = {slave}\nplaintext = true\n'
    )
    out = python(
        "-m", "tools", "status", timeout_s=60, env={**ENV, "RCS_CONFIG_DIR": str(tmp_path)}
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("state        ready")


def test_bench_prints_a_verdict_beside_every_target() -> None:
    out = run("bench", "protocol", "-n", "300", "--repeat", "1")
    assert out.returncode == 0, out.stderr
    targets = [x for x in out.stdout.splitlines() if x.startswith("target:")]
    assert len(targets) == 4
    assert all(x.endswith(("— met", "— not met")) for x in targets), targets
    data = json.loads(run("bench", "protocol", "-n", "300", "--repeat", "1", "--json").stdout)
    assert [t["name"] for t in data["targets"]] == [
        "Step encode/s",
        "Step decode/s",
        "StepAck encode/s",
        "StepAck decode/s",
    ]
    for t in data["targets"]:
        assert t["met"] == (t["value"] >= t["limit"])


def test_the_command_table_names_every_command_its_module_registers() -> None:
    """`COMMANDS` is the one list of commands: every module in tools/commands that registers a
    command is in it, and each name is registered by the module the table says."""
    import importlib
    import pkgutil

    import tools.commands
    from tools.commands import COMMANDS

    found: dict[str, str] = {}
    for info in pkgutil.iter_modules(tools.commands.__path__):
        module = importlib.import_module(f"tools.commands.{info.name}")
        sub = argparse.ArgumentParser().add_subparsers()
        module.register(sub)
        found.update(dict.fromkeys(sub.choices, info.name))
    assert found == COMMANDS


def test_a_command_imports_only_its_own_module() -> None:
    """pip's lazy command table: `rcs config check` never imports the other commands' modules
    (nor any benchmark), and `rcs bench protocol` imports that benchmark alone."""
    probe = (
        "import sys; from tools.cli import main; rc = main(sys.argv[1:]); "
        "print(sorted(m for m in sys.modules if m.startswith(('tools.commands.', 'tools.bench.'))))"
    )
    example = str(ROOT / "systemd" / "slave.example.toml")
    for argv, expected in (
        (["config", "check", example], ["tools.commands.config"]),
        (
            ["bench", "protocol", "-n", "300", "--repeat", "1", "--json"],
            ["tools.commands.bench", "tools.bench.protocol"],
        ),
    ):
        out = python("-c", probe, *argv, timeout_s=120)
        loaded = out.stdout.strip().splitlines()[-1]
        assert loaded == repr(sorted(expected)), (argv, out.stdout[-500:], out.stderr[-500:])


def test_every_benchmark_module_is_named_by_its_file() -> None:
    from tools.bench import discover

    benches = discover()
    assert len(benches) >= 10
    for name, module in benches.items():
        assert name == module.NAME, module.__name__


#: the commands that print no JSON, and why (every other command takes --json and --json-out)
NO_JSON = {
    ("certs",): "writes certificate files, nothing to report",
    ("config", "check"): "a verdict: exit code and one line",
    ("drive", "sim"): "a server that runs until stopped",
    ("watch",): "a live terminal view",
}


def test_every_command_follows_the_json_convention() -> None:
    """`--json` prints JSON on stdout and `--json-out PATH` writes it, on every command that
    reports anything, both from `add_json_options` (the old `--json PATH.json` is its
    deprecated spelling; no command has a `--json` of its own)."""
    without = set()
    for path, parser in LEAVES:
        options = {o: a for a in parser._actions for o in a.option_strings}
        if "--json" not in options and "--json-out" not in options:
            without.add(path)
            continue
        flag, out = options["--json"], options.get("--json-out")
        assert out is not None and out.dest == "json_out" and out.metavar == "PATH", path
        assert (flag.dest, flag.nargs, flag.const, flag.default) == ("json", "?", True, False), path
        assert "JSON on stdout" in (flag.help or "") and "JSON" in (out.help or ""), path
    assert without == set(NO_JSON)


def test_json_targets_and_the_deprecated_spelling(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tools.commands import add_json_options, emit_json

    parser = argparse.ArgumentParser()
    add_json_options(parser, "it")
    data = {"a": 1.5}
    assert emit_json(parser.parse_args(["--json"]), data, "rcs x")
    assert json.loads(capsys.readouterr().out) == data
    out = tmp_path / "sub" / "o.json"
    assert not emit_json(parser.parse_args(["--json-out", str(out)]), data, "rcs x")
    assert json.loads(out.read_text()) == data and capsys.readouterr() == ("", "")
    old = tmp_path / "old.json"
    assert not emit_json(parser.parse_args(["--json", str(old)]), data, "rcs x")
    assert json.loads(old.read_text()) == data
    said = capsys.readouterr()
    assert said.out == "" and said.err == (
        "rcs x: note: --json PATH is deprecated, use --json-out PATH\n"
    )
    with pytest.raises(SystemExit) as exit_:
        emit_json(parser.parse_args(["--json", "out.txt"]), data, "rcs x")
    assert exit_.value.code == 2 and "--json takes no value" in capsys.readouterr().err


def test_json_out_writes_what_json_prints_in_a_real_process(tmp_path: Path) -> None:
    example = str(ROOT / "systemd" / "slave.example.toml")
    printed = run("config", "show", "--config", example, "--json", timeout=60)
    assert printed.returncode == 0 and printed.stderr == "", printed
    target = tmp_path / "show.json"
    written = run("config", "show", "--config", example, "--json-out", str(target), timeout=60)
    assert written.returncode == 0, written.stderr
    assert json.loads(target.read_text()) == json.loads(printed.stdout)
    assert written.stdout.startswith("slave configuration from")  # the human text beside it


def test_a_benchmark_file_that_is_missing_is_one_line_before_any_timing(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as info:
        main(["bench", "inference", "--combined", "/nonexistent/plant+gru.onnx"])
    assert (
        str(info.value)
        == "rcs bench inference: --combined /nonexistent/plant+gru.onnx: no such file"
    )
    assert "Traceback" not in capsys.readouterr().err
