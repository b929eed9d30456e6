"""`rcs`: one entry point; `tools.commands.COMMANDS` names the module of every sub-command (each
module defines `register(subparsers)` and sets `func` on its parser). Only the module of the
command being run is imported (as pip's command table does): `rcs status` does not load the
analysis, training and benchmark code. `rcs --help` and the tests build the whole parser.

Conventions every command follows (tests/test_cli_conventions.py checks them):
- `--json` prints JSON on stdout; `--json-out PATH` writes it to a file; `--out PATH` is any
  other output file; `--device` is a serial device, `--port` a TCP port.
- Every option has help text, and `--help` shows its default.
- Exit codes: 0 ok, 1 failure, 2 usage (a bad option or argument), 130 interrupted; a closed
  stdout (`rcs status --json | head`) ends quietly with 141, as SIGPIPE would.
- No traceback reaches the user: a failure is one line on stderr, `rcs COMMAND: what happened`
  (`RCS_DEBUG=1` shows the traceback of an unexpected error).
"""

from __future__ import annotations

import os

# The offline tools solve many small problems (fits of a few parameters, 3-step windows): a
# multi-threaded BLAS spends more on waking threads than it saves (rcs analyze: 16 s → 9 s on
# 2 cores). Set before numpy is first imported; an explicit setting in the environment wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import sys  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from typing import Any, NoReturn  # noqa: E402

from firmware_shims.daemon.config import package_version  # noqa: E402
from tools import commands  # noqa: E402
from tools.commands import COMMANDS  # noqa: E402

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED, EXIT_PIPE = 0, 1, 2, 130, 141

#: optional packages and the extra that installs them (pyproject.toml)
EXTRAS = {
    "torch": "train",
    "matplotlib": "tools",
    "onnx": "tools",
    "onnxscript": "tools",
    "gpiod": "pi",
    "spidev": "pi",
}


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Descriptions as written; an option's default after its help, unless there is nothing
    to show (no default, a switch) or the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (
            not action.option_strings
            or action.default in (None, False, [], argparse.SUPPRESS)
            or "default" in text
        ):
            return text
        return super()._get_help_string(action) or text


class RcsParser(argparse.ArgumentParser):
    """Every `rcs` parser: shows defaults, and reports a usage error in one line, from the
    deepest sub-command that parsed (so an unknown option names `rcs drive jog`, not `rcs`)."""

    deepest: RcsParser | None = None

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def parse_known_args(self, args: Any = None, namespace: Any = None) -> Any:
        RcsParser.deepest = self
        return super().parse_known_args(args, namespace)

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


def command_named(argv: Sequence[str]) -> str | None:
    """The sub-command `argv` asks for (its first word that is not an option), if it is one."""
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in COMMANDS else None


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The `rcs` parser: with `only`, just that command's module is imported and registered
    (with the other commands that module registers); without, every command (for `--help`)."""
    parser = RcsParser(
        prog="rcs",
        description="Robotic catheter system: diagnostics, loopback, analysis.",
        epilog="Exit codes: 0 ok, 1 failure, 2 usage, 130 interrupted, 141 stdout closed.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    sub = parser.add_subparsers(
        dest="command", metavar="COMMAND", required=True, parser_class=RcsParser
    )
    modules = [COMMANDS[only]] if only else sorted(set(COMMANDS.values()))
    for name in modules:
        importlib.import_module(f"tools.commands.{name}").register(sub)
    return parser


def missing_extra_message(exc: ModuleNotFoundError) -> str | None:
    """What to install for a missing optional package, or None if it is not one of ours."""
    top = (exc.name or "").partition(".")[0]
    extra = EXTRAS.get(top)
    if extra is None:
        return None
    return f"needs {top}, which is not installed: pip install 'rcs-teleop[{extra}]'"


def main(argv: list[str] | None = None) -> int:
    commands.ARGV = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(command_named(commands.ARGV))
    args, extra = parser.parse_known_args(argv)
    if extra:
        (RcsParser.deepest or parser).error(f"unrecognized arguments: {' '.join(extra)}")
    name = f"rcs {args.command}"
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader went away (`| head`): not our failure; keep the interpreter's final flush
        # from raising again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_PIPE
    except ModuleNotFoundError as exc:
        message = missing_extra_message(exc)
        if message is None:
            raise
        print(f"{name}: {message}", file=sys.stderr)
        return EXIT_FAILURE
    except OSError as exc:  # a file or device that is not there, or not ours
        if os.environ.get("RCS_DEBUG"):
            raise
        what = f": {exc.filename}" if exc.filename else ""
        print(f"{name}: {exc.strerror or exc}{what}", file=sys.stderr)
        return EXIT_FAILURE
    except Exception as exc:
        if os.environ.get("RCS_DEBUG"):
            raise
        text = " ".join(str(exc).split()) or "(no detail)"
        print(
            f"{name}: unexpected {type(exc).__name__}: {text} (RCS_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
