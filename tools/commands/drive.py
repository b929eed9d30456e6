"""`rcs drive ...`: talk Modbus directly to an AZD-KD (bring-up, wiring checks, setting the
reference) when no slave daemon owns the bus, or run the simulated driver standalone on a pty so
that mbpoll, a bench or a daemon can talk to it. (`rcs status` / `rcs reset` go through the
slave daemon instead.) It speaks the Oriental Motor AZD-KD's registers only (`[drive] backend =
"azd_kd"`): a robot with another drive has no direct command here; `rcs jog`, `rcs home` and
`rcs zero` reach any drive through the slave daemon.

The bus, the axes (device ids, mechanics) and the soft limits come from the slave's
configuration (`--config`, default /etc/rcs/slave.toml when present, plus `--set`); `--device`,
`--device-id`, `--baudrate` and `--parity` override it. `jog` and `home` never leave the soft
limits of that configuration."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from firmware_shims.daemon.clock import make_clock
from firmware_shims.daemon.config import ConfigError, default_config_path, load_config
from firmware_shims.daemon.logs import configure_logging
from firmware_shims.daemon.tasks import stop_on_signals
from protocol.messages import Axis
from tools.commands import add_json_options, emit_json

if TYPE_CHECKING:  # the drive stack (pymodbus) is imported when a drive command runs
    from firmware_shims.drive.azd_kd.drive import AzdKdAxisConfig, AzdKdDrive

AXES = {"translation": Axis.TRANSLATION, "rotation": Axis.ROTATION}
UNITS = {Axis.TRANSLATION: "mm", Axis.ROTATION: "deg"}
JOG_SPEED = {Axis.TRANSLATION: 5.0, Axis.ROTATION: 30.0}  # mm/s, deg/s


class DriveCommandError(Exception):
    """A refusal or a set-up problem: one line, exit 1 (or `code`)."""

    def __init__(self, message: str, code: int = 1) -> None:
        self.code = code
        super().__init__(message)


def _connection_options(p: argparse.ArgumentParser, *, axis_option: bool = True) -> None:
    p.add_argument(
        "--config",
        default=None,
        help="the slave's TOML configuration ([drive], [translation], [rotation]); "
        "default /etc/rcs/slave.toml when present",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a configuration value, e.g. translation.max_mm=120",
    )
    p.add_argument(
        "--device",
        default=None,
        help="serial device of the RS485 bus, e.g. /dev/ttyAMA0 (default: [drive] "
        "port of the configuration)",
    )
    if axis_option:  # `rcs drive zero rotation`, as `rcs zero rotation`; --axis kept
        p.add_argument(
            "axis_name",
            metavar="AXIS",
            nargs="?",
            choices=sorted(AXES),
            default=None,
            help="which driver on the bus (default: translation)",
        )
        p.add_argument("--axis", choices=sorted(AXES), default=None, help="the same as AXIS")
    p.add_argument(
        "--device-id",
        type=int,
        default=None,
        help="Modbus id (default: the axis' device_id in the configuration: 1 "
        "translation, 2 rotation)",
    )
    p.add_argument(
        "--baudrate",
        type=int,
        default=None,
        help="default: [drive] baudrate of the configuration (115200)",
    )
    p.add_argument(
        "--parity",
        choices=["N", "E", "O"],
        default=None,
        help="E for a real driver (8E1, the default), N on a pty",
    )
    p.add_argument("--timeout-s", type=float, default=0.2, help="per request")
    add_json_options(p, "what was done and the driver's state")


def _axis_name(args: argparse.Namespace) -> str:
    """AXIS or --axis (one of them, or both the same; translation when neither)."""
    given = [a for a in (args.axis_name, getattr(args, "axis", None)) if a is not None]
    if len(set(given)) > 1:
        raise DriveCommandError(f"AXIS {given[0]} and --axis {given[1]} disagree: give one")
    return given[0] if given else "translation"


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "drive",
        help="the AZD-KD driver only, over Modbus RTU, with the slave stopped: diagnostics, "
        "jog, home, zero, and its simulator",
        description=__doc__,
    )
    dsub = parser.add_subparsers(dest="drive_command", metavar="ACTION", required=True)
    for name, help_text in (
        ("status", "read status bits, alarm (named) and positions"),
        ("reset", "pulse ALM-RST to clear the driver's alarm"),
        ("stop", "pulse STOP (halts a motion in progress)"),
    ):
        p = dsub.add_parser(name, help=help_text)
        _connection_options(p)
        p.set_defaults(func=_run, action=name)
    p = dsub.add_parser("jog", help="move one axis by DISTANCE, inside the soft limits")
    p.add_argument(
        "axis_name", metavar="AXIS", choices=sorted(AXES), help="translation (mm) or rotation (deg)"
    )
    p.add_argument(
        "distance",
        metavar="DISTANCE",
        type=float,
        help="signed distance in mm (translation) or deg (rotation)",
    )
    p.add_argument(
        "--speed",
        "--speed-mm-s",
        "--speed-deg-s",
        dest="speed",
        type=float,
        default=None,
        help="mm/s or deg/s (default: 5 mm/s, 30 deg/s; at most the configured max speed)",
    )
    _connection_options(p, axis_option=False)
    p.set_defaults(func=_run, action="jog")
    p = dsub.add_parser("home", help="ZHOME: return to the home position set by `zero`")
    p.add_argument(
        "--home-timeout-s", type=float, default=30.0, help="how long the return may take"
    )
    _connection_options(p)
    p.set_defaults(func=_run, action="home")
    p = dsub.add_parser("zero", help="P-PRESET: make the present position the reference")
    p.add_argument(
        "--at", type=float, default=0.0, help="the coordinate the present position gets, mm or deg"
    )
    _connection_options(p)
    p.set_defaults(func=_run, action="zero")
    p = dsub.add_parser("sim", help="run the simulated driver (ids 1 and 2) on a pty")
    p.add_argument("--link", required=True, help="path of the client end (symlink)")
    p.add_argument("--baudrate", type=int, default=115200, help="for line timing")
    p.add_argument("--byte-timing", action="store_true", help="emulate 8E1 character times")
    p.add_argument(
        "--time-scale", type=float, default=1.0, help="simulated time runs this many times faster"
    )
    p.add_argument("--sigma-mm", type=float, default=None, help="plant: paper Eq. 5 sigma")
    p.add_argument(
        "--pty", choices=["relay", "socat"], default="relay", help="how the pty pair is made"
    )
    p.add_argument(
        "--reply-delay-ms",
        type=float,
        default=0.0,
        help="the drivers' transmission waiting time before every reply",
    )
    p.add_argument("--log-level", default="info", help="structlog level")
    p.set_defaults(func=_sim)


@dataclass
class _DriveAxis:
    """The driver of one axis and its soft limits, from the slave's configuration."""

    drive: AzdKdDrive
    axis: Axis
    lo: float  # soft limits, machine units
    hi: float
    max_speed: float

    @property
    def name(self) -> str:
        return f"{self.axis.name.lower()} (id {self.drive.device_id})"

    @property
    def unit(self) -> str:
        return UNITS[self.axis]


def _drive_axis(args: argparse.Namespace) -> _DriveAxis:
    from firmware_shims.drive.azd_kd.bus import ModbusBus, PortLine
    from firmware_shims.drive.azd_kd.config import AzdKdConfig, AzdKdSimConfig
    from firmware_shims.drive.azd_kd.drive import AzdKdDrive
    from slave_daemon.config import SlaveConfig

    path = args.config or default_config_path("slave")
    try:
        cfg = load_config(SlaveConfig, path, args.set)
    except ConfigError as exc:
        raise DriveCommandError(" ".join(str(exc).split()), code=2) from exc
    drive_cfg = cfg.drive
    bus_cfg = drive_cfg if isinstance(drive_cfg, AzdKdConfig | AzdKdSimConfig) else AzdKdConfig()
    port = args.device
    if port is None and isinstance(drive_cfg, AzdKdConfig):
        port = drive_cfg.port
    if port is None and isinstance(drive_cfg, AzdKdSimConfig):
        port = drive_cfg.link
    if port is None:
        raise DriveCommandError(
            f"no serial device: give --device DEV, or a configuration whose [drive] backend = "
            f'"azd_kd" names its port (this one: {drive_cfg.backend!r})',
            code=2,
        )
    if args.parity:
        parity = args.parity
    elif isinstance(drive_cfg, AzdKdConfig):
        parity = drive_cfg.parity
    else:
        parity = "N" if isinstance(drive_cfg, AzdKdSimConfig) and not args.device else "E"
    if isinstance(drive_cfg, AzdKdConfig):
        _refuse_if_a_slave_runs(cfg.link.host, cfg.link.port)
    axis = AXES[_axis_name(args)]
    axis_cfg: AzdKdAxisConfig = (
        bus_cfg.translation if axis is Axis.TRANSLATION else bus_cfg.rotation
    )
    if args.device_id is not None:
        axis_cfg = axis_cfg.model_copy(update={"device_id": args.device_id})
    bus = ModbusBus(
        PortLine(port),
        baudrate=args.baudrate or bus_cfg.baudrate,
        parity=parity,
        stopbits=bus_cfg.stopbits,
        timeout_s=args.timeout_s,
    )
    drive = AzdKdDrive(axis, bus, axis_cfg, clock=make_clock(1.0), bits=bus_cfg.bits)
    if axis is Axis.TRANSLATION:
        t = cfg.translation
        return _DriveAxis(drive, axis, t.min_mu, t.max_mu, t.max_speed_mu_s)
    r = cfg.rotation
    return _DriveAxis(drive, axis, r.min_mu, r.max_mu, r.max_speed_mu_s)


def _refuse_if_a_slave_runs(host: str, port: int) -> None:
    """Two Modbus masters on one RS485 bus garble each other's frames: with the real robot's
    configuration, refuse while its slave daemon listens."""
    import socket

    local = "127.0.0.1" if host in ("0.0.0.0", "", "::") else host
    try:
        with socket.create_connection((local, port), timeout=0.5):
            pass
    except OSError:
        return  # nothing listens: the bus is ours
    raise DriveCommandError(
        f"a slave daemon is running ({local}:{port} answers) and owns the bus: stop it first "
        "(systemctl stop rcs-slave)"
    )


def _yes(flag: object) -> str:
    return ("yes" if flag else "no") if isinstance(flag, bool) else str(flag)


async def _act(args: argparse.Namespace, t: _DriveAxis) -> tuple[str, dict[str, Any]]:
    """Do the action; (what was done, in a sentence; the drive's state afterwards)."""
    d, u = t.drive, t.unit
    await d.open()
    if args.action == "status":
        return "", await d.read_state()
    if args.action == "reset":
        before = await d.read_state()
        await d.reset_alarm()
        after = await d.read_state()
        if not before["alarm_code"]:
            done = f"{t.name}: ALM-RST pulsed; there was no alarm"
        elif after["alarm_code"]:
            done = (
                f"{t.name}: ALM-RST pulsed but alarm 0x{after['alarm_code']:02X} "
                f"({after['alarm']}) remains: {after.get('hint', '')}"
            )
        else:
            done = f"{t.name}: alarm 0x{before['alarm_code']:02X} ({before['alarm']}) cleared"
        return done, after
    if args.action == "stop":
        before = await d.read_state()
        await d.stop()
        after = await d.read_state()
        was = "moving" if before["move"] else "idle"
        return (
            f"{t.name}: STOP pulsed (the axis was {was}); now at {after['feedback_mu']:.3f} {u}"
        ), after
    if args.action == "jog":
        speed = JOG_SPEED[t.axis] if args.speed is None else args.speed
        if not 0 < speed <= t.max_speed:
            raise DriveCommandError(
                f"jog speed {speed:g} {u}/s: must be above 0 and at most "
                f"the configured max speed {t.max_speed:g} {u}/s",
                code=2,
            )
        start = await d.read_position_mu()
        end = start + args.distance
        _inside(t, end, f"the jog would end at {end:.3f} {u}")
        result = await d.jog(args.distance, speed)
        state = await d.read_state()
        return (
            f"{t.name}: jogged {args.distance:+.3f} {u} at {speed:g} {u}/s: "
            f"{start:.3f} → {result.position_mu:.3f} {u} (command "
            f"{state['command_mu']:.3f} {u}, {result.move_s:.2f} s)"
        ), state
    if args.action == "home":
        home = await d.home_position_mu()
        _inside(
            t,
            home,
            f"home is at {home:.3f} {u}",
            hint="zero the axis where its home should be (rcs drive zero --at X), or set "
            "the soft limits to include it",
        )
        start = await d.read_position_mu()
        end = await d.home(args.home_timeout_s)
        return f"{t.name}: returned home: {start:.3f} → {end:.3f} {u}", await d.read_state()
    was_mu, now_mu = await d.preset_position(args.at)
    return (
        f"{t.name}: position preset: was {was_mu:.3f} {u}, now {now_mu:.3f} {u} (rcs drive "
        "home returns here; the driver keeps it across power cycles)"
    ), await d.read_state()


def _inside(t: _DriveAxis, position: float, what: str, hint: str = "") -> None:
    if not t.lo <= position <= t.hi:
        raise DriveCommandError(
            f"refused: {what}, outside the soft limits [{t.lo:g}, {t.hi:g}] {t.unit} of the "
            f"slave configuration; nothing moved" + (f" ({hint})" if hint else "")
        )


async def _with_drive(args: argparse.Namespace) -> int:
    from firmware_shims.drive import DriveFault

    configure_logging("console", "error")
    logging.getLogger().setLevel(logging.ERROR)  # pymodbus' connect warnings: we say it once
    prog = f"rcs drive {args.action}"
    try:
        t = _drive_axis(args)
    except DriveCommandError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return exc.code
    try:
        done, state = await _act(args, t)
    except DriveCommandError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return exc.code
    except DriveFault as fault:
        hint = f" (hint: {fault.hint})" if fault.hint else ""
        print(f"{prog}: {fault.reason.name}: {fault.detail}{hint}", file=sys.stderr)
        return 1
    finally:
        with contextlib.suppress(DriveFault, OSError):
            await t.drive.close()
    if not emit_json(args, {"action": args.action, "done": done, **state}, prog):
        if done:
            print(done)
        for key, value in state.items():
            shown = f"{value:.4f}" if isinstance(value, float) else _yes(value)
            print(f"  {key:15} {shown}")
    return 0 if args.action != "status" or not state["alm_a"] else 1


def _run(args: argparse.Namespace) -> int:
    return asyncio.run(_with_drive(args))


def _sim(args: argparse.Namespace) -> int:
    from firmware_shims.drive.azd_kd.config import AzdKdSimConfig
    from firmware_shims.drive.azd_kd.sim import SimLine, sim_axes

    configure_logging("console", args.log_level)
    if not 0.0 <= args.reply_delay_ms <= 100.0:
        print("rcs drive sim: --reply-delay-ms must be 0 to 100", file=sys.stderr)
        return 2
    folder = Path(args.link).parent
    if not folder.is_dir():  # said before anything starts (the link is made once drivers listen)
        print(
            f"rcs drive sim: cannot open the pty at {args.link}: no folder {folder}",
            file=sys.stderr,
        )
        return 1

    async def main() -> int:
        cfg = AzdKdSimConfig(
            sigma_mm=args.sigma_mm,
            baudrate=args.baudrate,
            byte_timing=args.byte_timing,
            pty=args.pty,
        )
        links = (args.link, args.link + ".dev") if args.pty == "socat" else (args.link, None)
        line = SimLine(
            sim_axes(cfg),
            make_clock(args.time_scale),
            baudrate=args.baudrate,
            byte_timing=args.byte_timing,
            pty_kind=args.pty,
            links=links,
            reply_delay_s=args.reply_delay_ms / 1e3,
        )
        try:
            await line.open()
        except OSError as exc:
            print(f"rcs drive sim: cannot open the pty at {args.link}: {exc}", file=sys.stderr)
            return 1
        print(f"simulated AZD-KD ids 1, 2 on {args.link} ({args.baudrate} 8N1)", flush=True)
        await stop_on_signals().wait()
        await line.close()
        return 0

    return asyncio.run(main())
