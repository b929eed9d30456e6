"""A drive backend is one config class, one factory and one registry line: a minimal drive
defined here, registered by the test, chosen by the ordinary `[drive]` configuration and driven
by the real slave (server, executor, limits) under a real master over loopback TCP. And the
registry itself: its unions reject unknown backends in one line, its kinds drive the
"simulated beside real" check, and choosing a backend imports only that backend."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from collections.abc import Iterator
from typing import Any, Literal

import pytest
from pydantic import BaseModel, ConfigDict, Field

from firmware_shims.daemon.clock import Clock
from firmware_shims.daemon.config import ConfigError, load_config
from firmware_shims.drive import Drive, DriveStats, MoveResult
from firmware_shims.registry import (
    CLAMP,
    DRIVE,
    FORCE,
    MOTION,
    Backend,
    BackendRegistry,
    Kind,
    UnknownBackend,
    backends_of,
    is_simulation_module,
)
from master_daemon.app import build_master
from master_daemon.config import MasterConfig
from protocol.messages import Axis
from protocol.steplog import read_steplog
from slave_daemon.app import SlaveApp, simulated_boundaries
from slave_daemon.config import SlaveConfig

pytestmark = pytest.mark.timeout(120)


class IdealDriveConfig(BaseModel):
    """The whole configuration of the test's backend: its name and where the carriage starts."""

    model_config = ConfigDict(extra="forbid")
    backend: Literal["ideal"] = "ideal"
    start_mm: float = 15.0
    speed_factor: float = Field(default=1.0, gt=0.0)  # moves take distance / (speed × this)


class IdealDrive(Drive):
    """Lands exactly on every target, after the time the move takes at the commanded speed."""

    def __init__(self, axis: Axis, start_mu: float, config: IdealDriveConfig, clock: Clock) -> None:
        self.axis = axis
        self.stats = DriveStats()
        self.position_mu = start_mu
        self.config = config
        self.clock = clock
        self.targets_mu: list[float] = []

    async def read_position_mu(self) -> float:
        return self.position_mu

    async def move_absolute(self, target_mu: float, speed_mu_s: float) -> MoveResult:
        move_s = abs(target_mu - self.position_mu) / (speed_mu_s * self.config.speed_factor)
        await self.clock.sleep(move_s)
        self.position_mu = target_mu
        self.stats.moves += 1
        self.targets_mu.append(target_mu)
        return MoveResult(target_mu, move_s)

    async def stop(self) -> None:
        """Nothing moves between calls."""

    async def reset_alarm(self) -> None:
        """It never alarms."""


def ideal_drives(config: IdealDriveConfig, clock: Clock) -> dict[Axis, Drive]:
    """The factory: `from_config(config, clock)`, the one shape every backend has."""
    return {
        Axis.TRANSLATION: IdealDrive(Axis.TRANSLATION, config.start_mm, config, clock),
        Axis.ROTATION: IdealDrive(Axis.ROTATION, 0.0, config, clock),
    }


@pytest.fixture
def ideal_backend(request: pytest.FixtureRequest) -> Iterator[None]:
    """The registry line, for one test (`kind` from the test's parameter, simulated if none)."""
    kind = getattr(request, "param", Kind.SIMULATED)
    DRIVE.register(Backend("ideal", IdealDriveConfig, ideal_drives, kind))
    SlaveConfig.model_rebuild(force=True)  # the [drive] union was built before the line
    try:
        yield
    finally:
        DRIVE.unregister("ideal")
        SlaveConfig.model_rebuild(force=True)


SCALE = 50.0


def _slave_config(*sets: str) -> SlaveConfig:
    return load_config(
        SlaveConfig,
        None,
        [
            "link.plaintext=true",
            "link.port=0",
            "link.link_timeout_s=2.0",
            f"time_scale={SCALE}",
            'compensation.kind="none"',
            'drive.backend="ideal"',
            *sets,
        ],
    )


@pytest.mark.usefixtures("ideal_backend")
async def test_a_drive_backend_defined_here_runs_under_the_real_slave(tmp_path: Any) -> None:
    config = _slave_config("drive.start_mm=20.0", "drive.speed_factor=2.0")
    assert isinstance(config.drive, IdealDriveConfig) and config.drive.start_mm == 20.0
    assert simulated_boundaries(config) == ["drive (ideal)", "clamp (sim)"]
    slave = SlaveApp(config)
    port = await slave.start()
    log_path = tmp_path / "steps.csv"
    master_cfg = load_config(
        MasterConfig,
        None,
        [
            "link.plaintext=true",
            f"link.port={port}",
            "link.link_timeout_s=2.0",
            f"time_scale={SCALE}",
            "reconnect.give_up_after_s=5.0",
            "exit_when_done=true",
            "motion.distance_mm=30.0",
            f'step_log="{log_path}"',
        ],
    )
    master = build_master(master_cfg)
    try:
        assert await asyncio.wait_for(master.run(), 90) == 0, master.failure
    finally:
        await slave.close()
    drive = slave.executor.axes[Axis.TRANSLATION].drive
    assert isinstance(drive, IdealDrive)
    cols = read_steplog(log_path)
    assert cols["step"].size == len(drive.targets_mu) > 0  # every step moved this drive
    assert drive.targets_mu[-1] == pytest.approx(50.0)  # 30 mm from where it started
    assert cols["slave_after_mm"][-1] == pytest.approx(50.0)


@pytest.mark.usefixtures("ideal_backend")
def test_the_registered_backend_is_validated_and_shown_like_any_other() -> None:
    with pytest.raises(ConfigError, match=r"drive\.ideal\.speed_factor: Input should be greater"):
        _slave_config("drive.speed_factor=0")
    with pytest.raises(ConfigError, match=r"drive\.ideal\.bogus: Extra inputs are not permitted"):
        _slave_config("drive.bogus=1")
    config = _slave_config()
    shown = [(c.section, c.backend, c.kind.value) for c in backends_of(config)]
    assert shown == [
        ("drive", "ideal", "SIMULATED"),
        ("force", "none", "absent (none)"),
        ("clamp", "sim", "SIMULATED"),
        ("position_sensor", "drive", "real"),
    ]
    assert config.model_dump(mode="json")["drive"] == {
        "backend": "ideal",
        "start_mm": 15.0,
        "speed_factor": 1.0,
    }


@pytest.mark.parametrize("ideal_backend", [Kind.REAL], indirect=True)
def test_a_real_registered_drive_refuses_a_simulated_clamp(ideal_backend: None) -> None:
    """The interlock check asks the registry what a drive is: no backend name is special."""
    with pytest.raises(ConfigError, match='clamp: backend "sim" is simulated but the drives'):
        _slave_config()
    assert _slave_config('clamp.backend="gpio"').clamp.backend == "gpio"


def test_an_unregistered_backend_is_one_clear_line() -> None:
    with pytest.raises(ConfigError) as err:
        load_config(SlaveConfig, None, ['drive.backend="ideal"'])
    assert str(err.value).splitlines()[1:] == [
        "  drive: unknown backend 'ideal' (known: sim, azd_kd, azd_kd_sim)"
    ]
    with pytest.raises(UnknownBackend, match="drive: unknown backend 'ideal'"):
        DRIVE.load("ideal")
    with pytest.raises(ValueError, match="already registered"):
        DRIVE.register(Backend("sim", IdealDriveConfig, ideal_drives, Kind.SIMULATED))


def test_a_section_without_a_backend_is_the_default_backend() -> None:
    config = load_config(SlaveConfig, None, ["drive.seed=3", "clamp.travel_s=0.1"])
    assert (config.drive.backend, config.clamp.backend, config.force.backend) == (
        DRIVE.default,
        CLAMP.default,
        FORCE.default,
    )
    assert load_config(MasterConfig).motion.backend == MOTION.default


@pytest.mark.parametrize("registry", [DRIVE, CLAMP, FORCE, MOTION], ids=lambda r: r.boundary)
def test_every_shipped_line_says_what_its_module_is(registry: BackendRegistry[Any]) -> None:
    """The kind in a line agrees with the naming rule the real-path import probe relies on."""
    for name in registry.names():
        factory = registry.load(name)
        module = factory.__module__
        assert is_simulation_module(module) == registry.is_simulated(name), (name, module)
        assert "backend" in registry.config_class(name).model_fields


PROBE = r"""
import json, sys
from firmware_shims.daemon.clock import Clock
from firmware_shims.daemon.config import load_config
from firmware_shims.registry import DRIVE
from slave_daemon.config import SlaveConfig
config = load_config(SlaveConfig, None, ['drive.backend="sim"'])
before = set(sys.modules)
DRIVE.build(config.drive, Clock())
built = sorted(m for m in sys.modules if m.startswith("firmware_shims") and m not in before)
loaded = sorted(m for m in before if m.startswith(("firmware_shims", "pymodbus")))
print(json.dumps([built, loaded]))
"""


def test_choosing_a_backend_imports_only_its_module() -> None:
    out = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=60, check=True
    )
    built, validated = json.loads(out.stdout.strip().splitlines()[-1])
    assert "firmware_shims.drive.sim" in built
    assert not [m for m in built if "azd_kd" in m]
    # validating the configuration loaded only the light config modules, no pymodbus
    assert not [m for m in validated if m.startswith("pymodbus")]
    assert "firmware_shims.drive.azd_kd.drive" not in validated
