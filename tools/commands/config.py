"""`rcs config check FILE`, `rcs config show [--config FILE] [--set KEY=VALUE]`: validate a
daemon configuration without touching any hardware, and print the effective configuration —
every setting with where it came from (default, file, --set) — and which boundaries are real
and which simulated.

With no --config, `show` reads /etc/rcs/slave.toml (or master.toml) when present, as the daemons
do (`$RCS_CONFIG_DIR` moves that directory)."""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from firmware_shims.daemon.config import (
    ConfigError,
    default_config_path,
    load_config,
    parse_override,
)
from firmware_shims.registry import backends_of
from tools.commands import add_json_options, emit_json

DAEMONS = ("slave", "master")


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "config",
        help="validate and show a daemon configuration",
        description=__doc__,
    )
    csub = parser.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    p = csub.add_parser("check", help="validate a configuration file (no hardware is opened)")
    p.add_argument("file", metavar="FILE", help="the TOML file to check")
    _common(p)
    p.set_defaults(func=_check)
    p = csub.add_parser("show", help="print the effective configuration and its backends")
    p.add_argument(
        "--config", default=None, help="TOML file (default: /etc/rcs/<daemon>.toml when present)"
    )
    _common(p)
    add_json_options(p, "the configuration")
    p.set_defaults(func=_show)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--daemon",
        choices=("auto", *DAEMONS),
        default="auto",
        help="whose configuration: auto guesses from the file name and sections",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a value, as the daemons' --set does",
    )


def _model(daemon: str) -> type[BaseModel]:
    if daemon == "master":
        from master_daemon.config import MasterConfig

        return MasterConfig
    from slave_daemon.config import SlaveConfig

    return SlaveConfig


def _read(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc


def _guess(daemon: str, path: Path | None, data: dict[str, Any]) -> str:
    if daemon != "auto":
        return daemon
    if path is not None:
        for name in DAEMONS:
            if name in path.name:
                return name
    # the sections only one daemon has tell the files apart
    slave, master = (set(_model(name).model_fields) for name in DAEMONS)
    if set(data) & (master - slave) and not set(data) & (slave - master):
        return "master"
    return "slave"


def _print_backends(config: BaseModel) -> None:
    for c in backends_of(config):
        print(f"  {c.section:<7} {c.backend:<13} {c.kind.value}")


def _files_named(config: Any) -> list[tuple[str, str]]:
    """(setting, path) of every file the configuration names that must exist at start-up."""
    out: list[tuple[str, str]] = []
    tls = config.link.tls
    if tls is not None:
        out += [(f"link.tls.{k}", getattr(tls, k)) for k in ("cert_file", "key_file", "ca_file")]
    comp = getattr(config, "compensation", None)
    for key in ("model_file", "plant_file"):
        value = getattr(comp, key, None) if comp is not None else None
        if value:
            out.append((f"compensation.{key}", value))
    return out


class _Loaded:
    def __init__(self, args: argparse.Namespace, path: Path | None) -> None:
        self.path = path
        self.file_data = _read(path)
        self.overrides = dict(parse_override(o) for o in args.set)
        self.daemon = _guess(args.daemon, path, self.file_data)
        self.config = load_config(_model(self.daemon), path, args.set)


def _fail(args: argparse.Namespace, exc: ConfigError) -> int:
    where = f"{args.file}: " if getattr(args, "file", None) else ""
    lines = str(exc).splitlines()
    head = lines[0].rstrip(":")
    if len(lines) == 1:
        print(f"rcs config {args.config_command}: {where}{head}", file=sys.stderr)
    for line in lines[1:]:
        print(f"rcs config {args.config_command}: {where}{line.strip()}", file=sys.stderr)
    return 1


def _check(args: argparse.Namespace) -> int:
    try:
        loaded = _Loaded(args, Path(args.file))
    except ConfigError as exc:
        return _fail(args, exc)
    print(f"{args.file}: a valid {loaded.daemon} configuration")
    _print_backends(loaded.config)
    for key, value in _files_named(loaded.config):
        if not Path(value).is_file():
            print(f"  note: {key} = {value!r} does not exist on this machine")
    return 0


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict) and value:
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: value}


def _field_keys(model: Any, data: Any, prefix: str = "") -> set[str]:
    """The dotted field names `data` sets in the loaded `model`: a key spelled as one of a
    field's aliases (`min_mm` for `min_mu`) counts as that field."""
    if not isinstance(data, dict):
        return {prefix[:-1]} if prefix else set()
    fields = type(model).model_fields if isinstance(model, BaseModel) else {}
    out: set[str] = set()
    for key, value in data.items():
        name = key
        for field_name, info in fields.items():
            alias = info.validation_alias
            choices = getattr(alias, "choices", [alias] if isinstance(alias, str) else [])
            if key == field_name or key in choices or key == info.alias:
                name = field_name
                break
        sub = getattr(model, name, None) if isinstance(model, BaseModel) else None
        if isinstance(value, dict) and value and isinstance(sub, BaseModel):
            out |= _field_keys(sub, value, f"{prefix}{name}.")
        elif isinstance(value, dict) and value:
            out |= {f"{prefix}{name}.{k}" for k in _flatten(value)}
        else:
            out.add(f"{prefix}{name}")
    return out


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    """{"a.b": v} → {"a": {"b": v}}."""
    out: dict[str, Any] = {}
    for dotted, value in flat.items():
        node = out
        *parents, last = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[last] = value
    return out


def _source(key: str, file_keys: set[str], set_keys: set[str]) -> str:
    def under(keys: set[str]) -> bool:
        return any(key == k or key.startswith(k + ".") for k in keys)

    return "--set" if under(set_keys) else "file" if under(file_keys) else "default"


def _show(args: argparse.Namespace) -> int:
    path = Path(args.config) if args.config else None
    if path is None:
        daemons = DAEMONS if args.daemon == "auto" else (args.daemon,)
        path = next((p for d in daemons if (p := default_config_path(d))), None)
    try:
        loaded = _Loaded(args, path)
    except ConfigError as exc:
        return _fail(args, exc)
    values = _flatten(loaded.config.model_dump(mode="json"))
    file_keys = _field_keys(loaded.config, loaded.file_data)
    set_keys = _field_keys(loaded.config, _nest(loaded.overrides))
    rows = [(k, v, _source(k, file_keys, set_keys)) for k, v in values.items()]
    if args.json or args.json_out:
        out = {
            "daemon": loaded.daemon,
            "file": str(path) if path else None,
            "backends": {
                c.section: {"backend": c.backend, "simulated": c.simulated, "kind": c.kind.value}
                for c in backends_of(loaded.config)
            },
            "settings": {k: {"value": v, "source": src} for k, v, src in rows},
        }
        if emit_json(args, out, "rcs config show"):
            return 0
    print(
        f"{loaded.daemon} configuration from {path or 'defaults only (no file)'}"
        + (f" with {len(set_keys)} --set override(s)" if set_keys else "")
    )
    print("backends:")
    _print_backends(loaded.config)
    print("settings (source in brackets):")
    width = max(len(k) for k, _, _ in rows)
    for key, value, src in rows:
        print(f"  {key:<{width}} = {_toml(value)}  [{src}]")
    return 0


def _toml(value: Any) -> str:
    if value is None:
        return "(unset)"
    return json.dumps(value)
