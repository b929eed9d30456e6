"""Drive backends, chosen by configuration: one place that turns a `[drive]` section into
`Drive` objects for both axes.

- "sim": in-process `SimDrive` (no bus at all; the fast path for unit tests).
- "azd_kd": the real AZD-KD drivers on an RS485 port (8E1 by default), translation and
  rotation as two device ids on one bus.
- "azd_kd_sim": the same client code, talking real Modbus RTU bytes over a pty pair to the
  register-level simulated driver started in-process (parity N: a pty refuses even parity).

The bus (and, for "azd_kd_sim", the pty and the simulated server) is opened by the first
drive's `open()` and closed by the last one's `close()`, so the executor's start/close own it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag

from firmware_shims.daemon.clock import Clock
from firmware_shims.drive import Drive
from firmware_shims.drive.azd_kd.bus import Line, ModbusBus
from firmware_shims.drive.azd_kd.drive import AzdKdAxisConfig
from firmware_shims.drive.azd_kd.registers import BitTable
from firmware_shims.registry import BackendRegistry
from protocol.messages import Axis

if TYPE_CHECKING:
    from firmware_shims.world.plant import PlantSpec

#: the backend assumed when a `[drive]` section (or a --set override) names none, and the
#: slave's default: real Modbus RTU bytes to the register-level simulated AZD-KD on a pty.
DEFAULT_BACKEND = "azd_kd_sim"


class _PlantChoice(BaseModel):
    """The simulated translation carriage: which plant model, where it starts."""

    model_config = ConfigDict(extra="forbid")
    plant_file: str | None = None  # JSON plant file; None = the default reference robot
    sigma_mm: float | None = Field(default=None, ge=0.0)  # override: paper Eq. 5 with this sigma
    seed: int = 0
    start_mm: float = 15.0  # where the carriage sits at start-up (inside the 15 mm limit zone)
    stroke_mm: tuple[float, float] = (0.0, 150.0)
    #: what the simulated feedback register reads: "carriage" (every effect of the plant, how
    #: every loopback figure was made) or "motor" (the real robot: only the effects before the
    #: motor's sensor, firmware_shims/world/plant/sensing.py)
    feedback_sees: Literal["carriage", "motor"] = "carriage"

    def plant(self) -> PlantSpec:
        # imported here: the plant is the simulated world, never loaded by real backends
        from firmware_shims.world.plant import baseline_plant, default_plant, load_plant

        if self.sigma_mm is not None:
            return baseline_plant(self.sigma_mm)
        return load_plant(self.plant_file) if self.plant_file else default_plant()


class SimDriveConfig(_PlantChoice):
    """In-process simulated carriage following a plant model (no bus at all)."""

    backend: Literal["sim"] = "sim"
    accel_mm_s2: float = Field(default=200.0, gt=0.0)


def _translation() -> AzdKdAxisConfig:
    return AzdKdAxisConfig(device_id=1)


def _rotation() -> AzdKdAxisConfig:
    # degrees of the tool per output turn; the belt is taken as 1:1 (set `gear` otherwise)
    return AzdKdAxisConfig(
        device_id=2, lead_mu=360.0, accel_mu_s2=3600.0, decel_mu_s2=3600.0, tolerance_mu=10.0
    )


class AzdKdBusConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    baudrate: int = Field(default=115200, ge=1200, le=921600)  # the driver's BAUD switch
    stopbits: Literal[1, 2] = 1
    timeout_s: float = Field(default=0.1, gt=0.0, le=5.0)  # per request
    read_retries: int = Field(default=2, ge=0, le=10)  # writes of a move are never resent
    # None: the spec's t3.5 (1.75 ms above 19200 baud); lower only for a measured driver
    frame_gap_s: float | None = Field(default=None, ge=0.0, le=0.1)
    # quiet after a broadcast (the drivers process it unanswered; the AZ's time is unknown)
    broadcast_gap_s: float = Field(default=5e-3, ge=0.0, le=0.1)
    bits: BitTable = BitTable()
    translation: AzdKdAxisConfig = Field(default_factory=_translation)
    rotation: AzdKdAxisConfig = Field(default_factory=_rotation)

    def bus(self, line: Line, parity: str) -> ModbusBus:
        return ModbusBus(
            line,
            baudrate=self.baudrate,
            parity=parity,
            stopbits=self.stopbits,
            timeout_s=self.timeout_s,
            read_retries=self.read_retries,
            frame_gap_s=self.frame_gap_s,
            broadcast_gap_s=self.broadcast_gap_s,
        )


class AzdKdConfig(AzdKdBusConfig):
    """Real AZD-KD drivers on an RS485 port."""

    backend: Literal["azd_kd"] = "azd_kd"
    port: str = "/dev/ttyAMA0"
    parity: Literal["N", "E", "O"] = "E"  # the drivers' default framing is 8E1


class AzdKdSimConfig(AzdKdBusConfig, _PlantChoice):
    """The real client against the register-level simulated driver on a pty pair."""

    backend: Literal["azd_kd_sim"] = "azd_kd_sim"
    parity: Literal["N"] = "N"  # a pty refuses even/odd parity
    byte_timing: bool = False  # emulate 115200 8E1 character times on the line
    pty: Literal["relay", "socat"] = "relay"
    link: str | None = None  # also name the client end (symlink), e.g. for mbpoll
    # the drivers' transmission waiting time: every reply waits this long more (the AZ's
    # parameter; Oriental's node manual's example uses 3 ms)
    reply_delay_s: float = Field(default=0.0, ge=0.0, le=0.1)


def _backend_of(value: Any) -> str:
    if isinstance(value, dict):
        return str(value.get("backend", DEFAULT_BACKEND))
    return str(getattr(value, "backend", DEFAULT_BACKEND))


DriveConfig = Annotated[
    Annotated[SimDriveConfig, Tag("sim")]
    | Annotated[AzdKdConfig, Tag("azd_kd")]
    | Annotated[AzdKdSimConfig, Tag("azd_kd_sim")],
    Discriminator(_backend_of),
]
AnyDriveConfig = SimDriveConfig | AzdKdConfig | AzdKdSimConfig


def default_drive_config() -> AnyDriveConfig:
    return {"sim": SimDriveConfig, "azd_kd": AzdKdConfig, "azd_kd_sim": AzdKdSimConfig}[
        DEFAULT_BACKEND
    ]()


BACKENDS = BackendRegistry(
    "drive",
    {
        "sim": "firmware_shims.drive.sim:build_sim_drives",
        "azd_kd": "firmware_shims.drive.azd_kd.drive:build_azd_kd_drives",
        "azd_kd_sim": "firmware_shims.drive.azd_kd.sim:build_sim_azd_kd_drives",
    },
)


def build_drives(config: AnyDriveConfig, clock: Clock) -> dict[Axis, Drive]:
    """Both axes from the configured backend (imported only now). The rotation axis is never
    compensated (same code path otherwise)."""
    return BACKENDS.load(config.backend)(config, clock)
