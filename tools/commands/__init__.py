"""Sub-commands of `rcs`: `COMMANDS` maps each command to the module that registers it (imported
by tools.cli only when that command runs), and the option helpers every command shares."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path
from typing import Any

#: command name → its module in this package (a module may register several: `status` also
#: registers `reset` and `stop`); tests/test_cli_conventions.py checks it against the modules
COMMANDS: dict[str, str] = {
    "analyze": "analyze",
    "bench": "bench",
    "calibrate": "calibrate",
    "certs": "certs",
    "config": "config",
    "drive": "drive",
    "evaluate": "evaluate",
    "home": "jog",
    "jog": "jog",
    "loopback": "loopback",
    "model": "model",
    "reset": "status",
    "status": "status",
    "stop": "status",
    "train": "train",
    "watch": "watch",
    "zero": "jog",
}

#: the words `rcs` is parsing (set by tools.cli.main): a command with sub-commands of its own
#: (`rcs bench NAME`) imports only the one asked for
ARGV: list[str] = []


def require(*modules: str) -> None:
    """Import optional packages before any work starts, so that a missing extra is reported
    (by tools.cli: "pip install 'rcs-teleop[EXTRA]'") at once, not after a long run."""
    for name in modules:
        importlib.import_module(name)


def add_json_options(p: argparse.ArgumentParser, what: str) -> None:
    """`--json` (JSON on stdout) and `--json-out PATH` (a file), the convention of every command.
    The old `--json PATH.json` still writes the file, with a deprecation note."""
    p.add_argument(
        "--json",
        nargs="?",
        const=True,
        default=False,
        metavar="",
        help=f"print {what} as JSON on stdout (the old `--json PATH.json` is a "
        "deprecated spelling of --json-out)",
    )
    p.add_argument("--json-out", metavar="PATH", default=None, help=f"write {what} as JSON here")


def json_targets(args: argparse.Namespace, prog: str) -> tuple[bool, str | None]:
    """(print JSON on stdout, file to write JSON to) from `add_json_options`' arguments."""
    if isinstance(args.json, str):
        if not args.json.endswith(".json"):
            print(
                f"{prog}: --json takes no value (got {args.json!r}); write --json-out PATH, "
                "or put --json after the other arguments",
                file=sys.stderr,
            )
            raise SystemExit(2)
        print(f"{prog}: note: --json PATH is deprecated, use --json-out PATH", file=sys.stderr)
        return False, args.json_out or args.json
    return bool(args.json), args.json_out


def emit_json(args: argparse.Namespace, data: Any, prog: str) -> bool:
    """`data` as JSON where `add_json_options`' arguments say (stdout, a file, both); True when
    it went to stdout, where it is then the whole output (no human text beside it)."""
    to_stdout, path = json_targets(args, prog)
    text = json.dumps(data, indent=2, default=float)
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text + "\n", encoding="utf-8")
    if to_stdout:
        print(text)
    return to_stdout


def add_out_option(
    p: argparse.ArgumentParser,
    help_text: str,
    *,
    default: str | None = None,
    aliases: tuple[str, ...] = (),
    required: bool = False,
) -> None:
    """`--out PATH`, the one spelling of an output path (old spellings kept as aliases)."""
    p.add_argument(
        "--out",
        *aliases,
        dest="out",
        metavar="PATH",
        default=default,
        required=required,
        help=help_text,
    )


def positive_float(text: str) -> float:
    """An argparse type: a number above 0 (a usage error otherwise)."""
    try:
        value = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from exc
    if not value > 0:  # also refuses nan
        raise argparse.ArgumentTypeError(f"must be above 0, got {text}")
    return value


def positive_int(text: str) -> int:
    """An argparse type: a whole number of at least 1."""
    try:
        value = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from exc
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text}")
    return value


def add_override_options(p: argparse.ArgumentParser) -> None:
    """`--slave-set` / `--master-set KEY=VALUE` (repeatable): the daemons' configuration
    overrides of every command or bench that starts a loopback pair."""
    for end, extra in (("slave", " (rcs config show lists them)"), ("master", "")):
        p.add_argument(
            f"--{end}-set",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help=f"override a {end} configuration value{extra}",
        )


def add_stroke_options(p: argparse.ArgumentParser, *, time_scale: float, note: str = "") -> None:
    """A loopback stroke (`rcs loopback`, `rcs bench tracking`): its length, the operator's
    speed, the seed and the simulated clock's scale (its default, and what it means there:
    `note`, differ by what is measured)."""
    p.add_argument("--distance-mm", type=positive_float, default=120.0, help="stroke length")
    p.add_argument(
        "--velocity-mm-s", type=positive_float, default=10.0, help="the operator's speed"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the plant and the operator")
    p.add_argument(
        "--time-scale",
        type=positive_float,
        default=time_scale,
        help=f"simulated time runs this many times faster than real time{note}",
    )


def add_calibration_options(p: argparse.ArgumentParser, *, runs: int, each: str = "") -> None:
    """A calibration's budgets and its candidate (`rcs calibrate`, and `rcs bench calibrate`
    for each of its robots: `each`)."""
    p.add_argument("--steps", type=int, default=2000, help=f"excitation step budget{each}")
    p.add_argument(
        "--epochs", type=int, default=150, help=f"training epochs{each} (default %(default)s)"
    )
    p.add_argument(
        "--sim-steps",
        type=int,
        default=6000,
        help="steps simulated from the extended plant for the second training variant (0: none)",
    )
    p.add_argument(
        "--candidate",
        choices=("auto", "gru", "plant", "plant+gru"),
        default="auto",
        help="the candidate: the GRU, the extended plant's inversion, or that plant plus a GRU "
        "learned on what it gets wrong (default auto: the one that predicts held-out recorded "
        "runs best)",
    )
    p.add_argument("--runs", type=int, default=runs, help="validation runs (both directions)")
    p.add_argument("--seed", type=int, default=0, help="seed of the design and the training")
