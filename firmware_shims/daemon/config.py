"""Configuration read and validated in one place (as Klipper does): a TOML file, then dotted
command-line overrides (`drive.sigma_mm=1.0`), validated by the daemon's pydantic model. A bad
file fails at start-up with the file, the field and what is wrong."""

from __future__ import annotations

import os
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationError, model_validator

from protocol.timers import MAX_LINK_TIMEOUT_S

M = TypeVar("M", bound=BaseModel)

#: where the daemons and `rcs` look for `slave.toml` / `master.toml` when no --config is given;
#: the environment variable moves it (tests, a second installation), empty means "look nowhere"
CONFIG_DIR_ENV = "RCS_CONFIG_DIR"
DEFAULT_CONFIG_DIR = "/etc/rcs"


class ConfigError(ValueError):
    pass


class TlsConfig(BaseModel):
    """Mutual TLS: our certificate and key, the private CA that signs the peer, and the name the
    peer's certificate must carry (CERT_REQUIRED alone only proves "signed by our CA")."""

    model_config = ConfigDict(extra="forbid")
    cert_file: str
    key_file: str
    ca_file: str
    peer_name: str


class LinkConfig(BaseModel):
    """The master–slave TCP link. Mutual TLS unless `plaintext` says explicitly that this is
    loopback mode (refused on any other address)."""

    model_config = ConfigDict(extra="forbid")
    host: str = "127.0.0.1"
    port: int = Field(default=5710, ge=0, le=65535)
    tls: TlsConfig | None = None
    plaintext: bool = False  # loopback mode only: no TLS, no authentication on TCP
    #: the deadman (slave) and the silence that drops the link (master): the same on both ends,
    #: the master refuses a session whose slave advertises another
    link_timeout_s: float = Field(default=0.5, gt=0.0, le=MAX_LINK_TIMEOUT_S)
    heartbeat_interval_s: float = Field(default=0.1, gt=0.0, le=10.0)
    #: slave: a connection that has not said Hello by then is closed (and its TLS handshake)
    handshake_timeout_s: float = Field(default=1.0, gt=0.0, le=30.0)
    #: slave: connections not yet past the handshake; the oldest is closed beyond this
    max_pending: int = Field(default=16, ge=1, le=1024)
    #: slave: a monitor's StatusRequest budget (token bucket); a flood past it is cut off
    status_rate_hz: float = Field(default=50.0, gt=0.0, le=10000.0)
    status_burst: int = Field(default=20, ge=1, le=10000)
    monitor_idle_s: float = Field(default=60.0, gt=0.0)
    #: slave: local administration (`rcs reset`, ...) on a Unix socket whose file permissions
    #: decide who may use it (e.g. /run/rcs/slave.sock, 0660, group rcs-admin); None: none
    admin_socket: str | None = None
    admin_socket_mode: int = Field(default=0o660, ge=0, le=0o777)
    #: master: actions unacknowledged at once; 2 sends the next step while one executes (the
    #: slave starts it on completion, no round trip: docs/protocol.md, "Look-ahead"). Opt-in.
    window: int = Field(default=1, ge=1, le=2)
    #: slave: the largest window it grants a master (1: stop-and-wait only)
    max_window: int = Field(default=2, ge=1, le=2)


def package_version() -> str:
    """The installed rcs-teleop version (for --version)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rcs-teleop")
    except PackageNotFoundError:
        return "unknown (not installed)"


def default_config_path(daemon: str) -> Path | None:
    """`/etc/rcs/<daemon>.toml` (or under `$RCS_CONFIG_DIR`) when that file exists, else None."""
    base = os.environ.get(CONFIG_DIR_ENV, DEFAULT_CONFIG_DIR)
    if not base:
        return None
    path = Path(base) / f"{daemon}.toml"
    return path if path.is_file() else None


def _set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = data
    for key in keys[:-1]:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {dotted}: {key} is not a section")
    node[keys[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """`a.b=value` with value parsed as TOML (so 1.5, true, "x", [1, 2] work; bare words are
    strings)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip(), value


def load_config(
    model: type[M],
    path: str | os.PathLike[str] | None = None,
    overrides: list[str] | dict[str, Any] | None = None,
) -> M:
    data: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        source = str(path)
        try:
            data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(f"cannot read config {path}: {exc.strerror}") from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{path}: not a UTF-8 text file (byte {exc.start})") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    if isinstance(overrides, dict):
        items = list(overrides.items())
    else:
        items = [parse_override(o) for o in overrides or []]
    for key, value in items:
        _set_dotted(data, key, value)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        lines = [
            f"  {'.'.join(str(p) for p in err['loc']) or '(top)'}: {err['msg']}"
            for err in exc.errors()
        ]
        raise ConfigError(f"invalid configuration ({source}):\n" + "\n".join(lines)) from exc


def machine_units(name: str, suffix: str = "") -> AliasChoices:
    """A per-axis key in machine units (`step_mu`), also spelled in the axis' own unit
    (`step_mm` for translation, `step_deg` for rotation), as configuration files write it."""
    return AliasChoices(f"{name}_mu{suffix}", f"{name}_mm{suffix}", f"{name}_deg{suffix}")


def with_axis_defaults(
    data: Any, model: type[BaseModel], defaults: dict[str, Callable[[], BaseModel]]
) -> Any:
    """A daemon's raw configuration with each per-axis section (`translation`, `rotation`)
    merged over that axis' own defaults, so a partial section keeps the rest."""
    if not isinstance(data, dict):
        return data
    data = dict(data)
    for axis, make in defaults.items():
        if axis in data:
            data[axis] = over_axis_defaults(model, make(), data[axis])
    return data


class AxisSections(BaseModel):
    """A daemon's configuration with per-axis sections (`translation`, `rotation`) of
    `AXIS_MODEL`: a partial section keeps its axis' other defaults (`AXIS_DEFAULTS`, the
    translation's and the rotation's)."""

    AXIS_MODEL: ClassVar[type[BaseModel]]
    AXIS_DEFAULTS: ClassVar[tuple[Callable[[], BaseModel], Callable[[], BaseModel]]]

    @model_validator(mode="before")
    @classmethod
    def _axis_defaults(cls, data: Any) -> Any:
        translation, rotation = cls.AXIS_DEFAULTS
        defaults = {"translation": translation, "rotation": rotation}
        return with_axis_defaults(data, cls.AXIS_MODEL, defaults)


def over_axis_defaults(model: type[BaseModel], defaults: BaseModel, section: Any) -> Any:
    """A partial per-axis section on top of that axis' defaults, its keys in any accepted
    spelling (`_mm`/`_deg` become the model's `_mu`)."""
    if not isinstance(section, dict):
        return section
    merged: dict[str, Any] = defaults.model_dump()
    for key, value in section.items():
        canonical = key.replace("_mm", "_mu").replace("_deg", "_mu")
        merged[canonical if canonical in model.model_fields else key] = value
    return merged
