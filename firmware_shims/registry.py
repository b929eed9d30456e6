"""Lazy backend registries: one per hardware boundary, every backend one line (python-can's
`BACKENDS` table in `can/interfaces/__init__.py`, name → where to import it from).

A line names the backend, its configuration class, its factory and what it is (real, simulated,
or the boundary declared absent). Everything else derives from the table: the configuration
section is a pydantic discriminated union of the config classes (a section annotated
`Annotated[BackendConfig, DRIVE]`), `backends_of(config)` lists the chosen backends for the
"simulated beside real" checks and `rcs config`, and `registry.build(section, clock)` imports
only the chosen backend's module and calls its factory. Config classes live in light modules
(pydantic only), so validating a configuration imports no hardware library and no simulation;
a Pi configured with real hardware never imports a simulation, a laptop in loopback mode never
imports spidev or gpiod. docs/backends.md: adding a backend, or a boundary.
"""

from __future__ import annotations

import enum
import importlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any, Generic, Protocol, TypeVar, Union

from pydantic import BaseModel, Discriminator, GetCoreSchemaHandler, Tag
from pydantic_core import CoreSchema, PydanticCustomError, core_schema

if TYPE_CHECKING:
    from firmware_shims.clamp import ClampActuator
    from firmware_shims.daemon.clock import Clock
    from firmware_shims.drive import Drive
    from firmware_shims.force import ForceSensor
    from firmware_shims.motion import MotionSource
    from firmware_shims.position_sensor import SensorsFor
    from protocol.messages import Axis

T = TypeVar("T")


class UnknownBackend(ValueError):
    """A configuration names a backend this boundary does not have."""


class Kind(enum.Enum):
    """What a backend is, as `rcs config` shows it."""

    REAL = "real"
    SIMULATED = "SIMULATED"
    ABSENT = "absent (none)"  # the robot has no such device, said explicitly


class BackendConfig(Protocol):
    """What every backend's configuration has: the name of its backend (the discriminator)."""

    @property
    def backend(self) -> str: ...


@dataclass(frozen=True)
class Backend:
    """One registry line. `config` and `factory` are "module:attribute" (imported when needed)
    or the objects themselves (a backend defined in a test). The factory is called as
    `factory(config, clock)` for every backend: a class's `from_config`, or a function."""

    name: str
    config: str | type[BaseModel]
    factory: str | Callable[[Any, Clock], Any]
    kind: Kind

    @property
    def simulated(self) -> bool:
        return self.kind is Kind.SIMULATED


def _resolve(target: str) -> Any:
    """The object a "module:attribute" target names (the attribute may be dotted:
    `Class.from_config`)."""
    module_name, _, path = target.partition(":")
    obj: Any = importlib.import_module(module_name)
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


class BackendRegistry(Generic[T]):
    """The backends of one boundary, building `T` (what that boundary's code talks to).

    An instance is also pydantic metadata: `Annotated[BackendConfig, DRIVE]` validates a section
    as the discriminated union of the registered config classes (`backend` picks the class; a
    section without `backend` is the default backend's)."""

    def __init__(self, boundary: str, default: str, backends: Iterable[Backend]) -> None:
        self.boundary = boundary
        self.default = default
        self._backends: dict[str, Backend] = {}
        for backend in backends:
            self.register(backend)

    def register(self, backend: Backend) -> None:
        """Add a backend. A configuration model whose schema is already built sees it after
        `Model.model_rebuild(force=True)`."""
        if backend.name in self._backends:
            raise ValueError(f"{self.boundary}: backend {backend.name!r} is already registered")
        self._backends[backend.name] = backend

    def unregister(self, name: str) -> None:
        del self._backends[self._entry(name).name]

    def names(self, kind: Kind | None = None) -> list[str]:
        return [n for n, b in self._backends.items() if kind is None or b.kind is kind]

    def _entry(self, name: str) -> Backend:
        try:
            return self._backends[name]
        except KeyError:
            raise UnknownBackend(f"{self.boundary}: {self._unknown(name)}") from None

    def _unknown(self, name: str) -> str:
        return f"unknown backend {name!r} (known: {', '.join(self._backends)})"

    def kind(self, name: str) -> Kind:
        return self._entry(name).kind

    def is_simulated(self, name: str) -> bool:
        return self._entry(name).simulated

    def config_class(self, name: str) -> type[BaseModel]:
        config = self._entry(name).config
        return _resolve(config) if isinstance(config, str) else config

    def default_config(self) -> Any:
        """The section as it is when the file has none: the default backend's defaults."""
        return self.config_class(self.default)()

    def load(self, name: str) -> Callable[[Any, Clock], T]:
        """The backend's factory, imported now (and nothing of the other backends)."""
        factory = self._entry(name).factory
        return _resolve(factory) if isinstance(factory, str) else factory

    def build(self, config: BackendConfig, clock: Clock) -> T:
        """The configured backend's object."""
        return self.load(config.backend)(config, clock)

    # pydantic: a section annotated with this registry is its discriminated union
    def _backend_of(self, value: Any) -> str:
        if isinstance(value, dict):
            return str(value.get("backend", self.default))
        return str(getattr(value, "backend", self.default))

    def _known(self, value: Any) -> Any:
        name = self._backend_of(value)
        if name not in self._backends:
            raise PydanticCustomError("unknown_backend", self._unknown(name))
        return value

    def __get_pydantic_core_schema__(
        self, source: Any, handler: GetCoreSchemaHandler
    ) -> CoreSchema:
        choices = tuple(Annotated[self.config_class(n), Tag(n)] for n in self._backends)
        union = Union[choices] if len(choices) > 1 else choices[0]  # noqa: UP007
        return core_schema.no_info_before_validator_function(
            self._known, handler.generate_schema(Annotated[union, Discriminator(self._backend_of)])
        )


@dataclass(frozen=True)
class Chosen:
    """One boundary section of a configuration and the backend it chose."""

    section: str
    backend: str
    registry: BackendRegistry[Any]

    @property
    def kind(self) -> Kind:
        return self.registry.kind(self.backend)

    @property
    def simulated(self) -> bool:
        return self.kind is Kind.SIMULATED


def backends_of(config: BaseModel) -> list[Chosen]:
    """Every boundary section of a daemon's configuration (a field annotated with a registry)
    and its chosen backend, in field order."""
    return [
        Chosen(section, getattr(config, section).backend, meta)
        for section, info in type(config).model_fields.items()
        for meta in info.metadata
        if isinstance(meta, BackendRegistry)
    ]


def is_simulation_module(module_name: str) -> bool:
    """The naming rule that keeps simulations recognisable: a module called `sim` or `sim_*`,
    or anything under `firmware_shims.world` (the simulated physics and operator)."""
    parts = module_name.split(".")
    if module_name.startswith("firmware_shims.world"):
        return True
    return any(p == "sim" or p.startswith("sim_") for p in parts)


REAL, SIMULATED, ABSENT = Kind.REAL, Kind.SIMULATED, Kind.ABSENT

# The slave's boundaries. The default drive: real Modbus RTU bytes to the register-level
# simulated AZD-KD on a pty (loopback mode).
DRIVE: BackendRegistry[dict[Axis, Drive]] = BackendRegistry(
    "drive",
    default="azd_kd_sim",
    backends=[
        Backend(
            "sim",
            "firmware_shims.drive.config:SimDriveConfig",
            "firmware_shims.drive.sim:build_sim_drives",
            SIMULATED,
        ),
        Backend(
            "azd_kd",
            "firmware_shims.drive.azd_kd.config:AzdKdConfig",
            "firmware_shims.drive.azd_kd.drive:build_azd_kd_drives",
            REAL,
        ),
        Backend(
            "azd_kd_sim",
            "firmware_shims.drive.azd_kd.config:AzdKdSimConfig",
            "firmware_shims.drive.azd_kd.sim:build_sim_azd_kd_drives",
            SIMULATED,
        ),
    ],
)
CLAMP: BackendRegistry[ClampActuator] = BackendRegistry(
    "clamp",
    default="sim",
    backends=[
        Backend(
            "none",
            "firmware_shims.clamp:NoClampConfig",
            "firmware_shims.clamp:NoClamp.from_config",
            ABSENT,
        ),
        Backend(
            "gpio",
            "firmware_shims.clamp:GpioClampConfig",
            "firmware_shims.clamp.gpio:GpioClamp.from_config",
            REAL,
        ),
        Backend(
            "sim_gpio",
            "firmware_shims.clamp:SimGpioClampConfig",
            "firmware_shims.clamp.sim_gpio:SimGpioClamp.from_config",
            SIMULATED,
        ),
        Backend(
            "sim",
            "firmware_shims.clamp:SimClampConfig",
            "firmware_shims.clamp.sim:SimClamp.from_config",
            SIMULATED,
        ),
    ],
)
POSITION_SENSOR: BackendRegistry[SensorsFor] = BackendRegistry(
    "position_sensor",
    default="drive",
    backends=[
        Backend(
            "drive",
            "firmware_shims.position_sensor:DriveFeedbackConfig",
            "firmware_shims.position_sensor:drive_feedback_from_config",
            REAL,
        ),
        Backend(
            "ls7366r",
            "firmware_shims.position_sensor:Ls7366rScaleConfig",
            "firmware_shims.position_sensor.ls7366r:from_config",
            REAL,
        ),
        Backend(
            "sim_ls7366r",
            "firmware_shims.position_sensor:SimLs7366rScaleConfig",
            "firmware_shims.position_sensor.sim_ls7366r:from_config",
            SIMULATED,
        ),
    ],
)
FORCE: BackendRegistry[ForceSensor] = BackendRegistry(
    "force",
    default="none",
    backends=[
        Backend(
            "none",
            "firmware_shims.force:ForceConfig",
            "firmware_shims.force:NullForceSensor.from_config",
            ABSENT,
        ),
        Backend(
            "serial",
            "firmware_shims.force:ForceConfig",
            "firmware_shims.force.serial:SerialForceSensor.from_config",
            REAL,
        ),
        Backend(
            "sim",
            "firmware_shims.force:ForceConfig",
            "firmware_shims.force.sim:SimForceSensor.from_config",
            SIMULATED,
        ),
    ],
)

# The master's boundary: the operator's hand.
MOTION: BackendRegistry[MotionSource] = BackendRegistry(
    "motion",
    default="profile",
    backends=[
        Backend(
            "profile",
            "firmware_shims.motion.config:ProfileMotionConfig",
            "firmware_shims.motion.sim:build_profile_source",
            SIMULATED,
        ),
        Backend(
            "operator",
            "firmware_shims.motion.config:OperatorMotionConfig",
            "firmware_shims.motion.sim:build_operator_source",
            SIMULATED,
        ),
        Backend(
            "sim_hardware",
            "firmware_shims.motion.config:SimHardwareMotionConfig",
            "firmware_shims.motion.sim_hardware:build_sim_hardware_source",
            SIMULATED,
        ),
        Backend(
            "hardware",
            "firmware_shims.motion.config:HardwareMotionConfig",
            "firmware_shims.motion.hardware:build_hardware_handle",
            REAL,
        ),
    ],
)
