"""Wire messages: frozen pydantic models with validated ranges and units in field names.

Units. Axis-generic fields use *machine units* (`_mu`, as LinuxCNC calls them): millimetres on
the translation axis, degrees on the rotation axis. Axis-specific fields carry their own unit
(`translation_mm`, `rotation_deg`). Durations are `_ms`/`_s`, forces `_n`.

Every model lists its binary layout in `WIRE` (see `protocol.codec`); the order there is the
order on the wire and is part of the protocol version.
"""

from __future__ import annotations

import enum
from typing import Annotated, Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from protocol.codec import Layout
from protocol.errors import Reason, RemoteProtocolError

#: hard bounds checked on every frame, whatever the slave's configuration says (that is tighter)
MAX_ABS_POSITION_MU = 100_000.0
MAX_ABS_DELTA_MU = 360.0
MAX_ABS_VELOCITY_MU_S = 10_000.0
U32_MAX = 2**32 - 1
U64_MAX = 2**64 - 1
#: actions unacknowledged at once, at most: one executing and one queued behind it
MAX_WINDOW = 2

PositionMu = Annotated[float, Field(ge=-MAX_ABS_POSITION_MU, le=MAX_ABS_POSITION_MU)]
DeltaMu = Annotated[float, Field(ge=-MAX_ABS_DELTA_MU, le=MAX_ABS_DELTA_MU)]
VelocityMuS = Annotated[float, Field(ge=-MAX_ABS_VELOCITY_MU_S, le=MAX_ABS_VELOCITY_MU_S)]
DurationMs = Annotated[float, Field(ge=0.0, le=3_600_000.0)]
Text = Annotated[str, Field(max_length=512)]


class Axis(enum.IntEnum):
    TRANSLATION = 0  # mm
    ROTATION = 1  # degrees


class StepMode(enum.IntEnum):
    UNIFORM = 0  # fixed step size (the paper's experiments)
    VARYING = 1  # the operator's own increments


class Role(enum.IntEnum):
    """What the connecting peer claims to be; `protocol.state` says what each role may send."""

    MASTER = 0  # the operator's handle: motion and clamp, one master at a time
    MONITOR = 1  # `rcs status`: read-only
    ADMIN = 2  # `rcs reset` / `rcs stop`: clears latched faults and halts, never moves


class AckStatus(enum.IntEnum):
    DONE = 0
    REJECTED = 1  # refused before anything was written to the drive
    FAULT = 2  # the drive faulted; the fault is latched until reset


class AckReason(enum.IntEnum):
    """Why a step was rejected or faulted (NONE for DONE)."""

    NONE = 0
    OUT_OF_LIMITS = 1
    SPEED_OUT_OF_RANGE = 2
    UNKNOWN_AXIS = 3
    STEP_TOO_LARGE = 4
    CLAMP_OPEN = 5
    FAULT_LATCHED = 6
    STOPPED = 7
    LINK_LOST = 8
    #: a look-ahead step refused before it started: the step before it did not complete (it
    #: was planned from where that one would have ended)
    PREVIOUS_REFUSED = 9
    DRIVE_TIMEOUT = 20
    DRIVE_CRC = 21
    DRIVE_EXCEPTION = 22
    DRIVE_ALARM = 23
    POSITION_MISMATCH = 24
    MOVE_TIMEOUT = 25
    DRIVE_NOT_READY = 26
    CLAMP_FAULT = 27  # the tool clamp did not reach the commanded position
    #: |measured − commanded position| past the axis's following-error limit (halted, latched)
    FOLLOWING_ERROR = 28
    #: the carriage was measured past a soft limit (halted, latched)
    BEYOND_LIMIT = 29
    INTERNAL = 99


class Message(BaseModel):
    """Base of every wire message."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    TYPE: ClassVar[int]
    WIRE: ClassVar[tuple[tuple[str, str], ...]] = ()
    _layout: ClassVar[Layout]

    def encode_payload(self) -> bytes:
        return self._layout.pack(self)

    @classmethod
    def decode_payload(cls, payload: bytes | bytearray) -> Message:
        values = cls._layout.unpack(payload)
        try:
            return cls.__pydantic_validator__.validate_python(values)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"])
            raise RemoteProtocolError(
                Reason.BAD_FIELD, f"{cls.__name__}.{where}: {first['msg']}"
            ) from exc


class Hello(Message):
    """Peer → slave, first frame of a connection. The header's session id names the peer
    instance: a master reconnecting with the same id resumes its step ledger (duplicates are
    replayed), unless another master has used the ledger since (`Reason.STALE_SESSION`)."""

    TYPE: ClassVar[int] = 1
    WIRE = (
        ("role", "B"),
        ("last_acked_seq", "Q"),
        ("heartbeat_interval_ms", "I"),
        ("software", "s"),
        ("window", "+B"),
    )
    role: Role = Role.MASTER
    last_acked_seq: int = Field(default=0, ge=0, le=U64_MAX)
    heartbeat_interval_ms: int = Field(default=100, ge=1, le=60_000)
    software: Text = ""
    #: actions the master asks to have unacknowledged at once: 1 stop-and-wait, 2 one step of
    #: look-ahead (a tail field: a Hello asking for 1 is the protocol's original bytes)
    window: int = Field(default=1, ge=1, le=MAX_WINDOW)


class HelloAck(Message):
    """Slave → peer: where the slave is, what it last executed, its limits and model, and the
    slave's fresh nonce for this connection: every later frame of the connection, both ways,
    carries it as its header session id, so frames captured from another connection are
    refused. The slave session fills it in (`SlaveSession.send`); 0 is never a valid nonce."""

    TYPE: ClassVar[int] = 2
    WIRE = (
        ("resumed", "?"),
        ("last_executed_seq", "Q"),
        ("translation_mm", "d"),
        ("translation_target_mm", "d"),
        ("rotation_deg", "d"),
        ("rotation_target_deg", "d"),
        ("translation_min_mm", "d"),
        ("translation_max_mm", "d"),
        ("max_step_mm", "d"),
        ("max_speed_mm_s", "d"),
        ("link_timeout_ms", "I"),
        ("clamp_closed", "?"),
        ("fault", "?"),
        ("session_nonce", "I"),
        ("model_id", "s"),
        ("window", "+B"),
        ("rotation_min_deg", "+o"),
        ("rotation_max_deg", "+o"),
        ("max_step_deg", "+o"),
        ("max_speed_deg_s", "+o"),
    )
    resumed: bool
    last_executed_seq: int = Field(ge=0, le=U64_MAX)
    translation_mm: PositionMu
    translation_target_mm: PositionMu
    rotation_deg: PositionMu
    rotation_target_deg: PositionMu
    translation_min_mm: PositionMu
    translation_max_mm: PositionMu
    max_step_mm: float = Field(gt=0.0, le=MAX_ABS_DELTA_MU)
    max_speed_mm_s: float = Field(gt=0.0, le=MAX_ABS_VELOCITY_MU_S)
    #: the slave's deadman; any u32 decodes, so that the master refuses a value it cannot use by
    #: name (`protocol.timers.link_timeout_refusal`) rather than as a malformed frame
    link_timeout_ms: int = Field(ge=0, le=U32_MAX)
    clamp_closed: bool = True
    fault: bool = False
    session_nonce: int = Field(default=0, ge=0, le=U32_MAX)
    model_id: Text = ""
    #: the window granted: at most the Hello's, at most the slave's `link.max_window`
    window: int = Field(default=1, ge=1, le=MAX_WINDOW)
    #: the rotation's soft limits, max step and max speed (tail fields; None: unknown, a slave
    #: that predates them: the master then learns them from the steps it refuses)
    rotation_min_deg: float | None = Field(
        default=None, ge=-MAX_ABS_POSITION_MU, le=MAX_ABS_POSITION_MU
    )
    rotation_max_deg: float | None = Field(
        default=None, ge=-MAX_ABS_POSITION_MU, le=MAX_ABS_POSITION_MU
    )
    max_step_deg: float | None = Field(default=None, gt=0.0, le=MAX_ABS_DELTA_MU)
    max_speed_deg_s: float | None = Field(default=None, gt=0.0, le=MAX_ABS_VELOCITY_MU_S)

    def rotation_limits(self) -> tuple[float, float] | None:
        """The rotation's soft limits, (min, max) in degrees; None when the slave did not say."""
        if self.rotation_min_deg is None or self.rotation_max_deg is None:
            return None
        return self.rotation_min_deg, self.rotation_max_deg


class Step(Message):
    """Master → slave: one discrete move. `target_mu` is the running sum of commanded deltas, so a
    repeated step (same sequence number) is recognisably the same move."""

    TYPE: ClassVar[int] = 3
    WIRE = (
        ("axis", "B"),
        ("mode", "B"),
        ("delta_mu", "d"),
        ("target_mu", "d"),
        ("master_v_mu_s", "d"),
        ("master_mu", "d"),
    )
    axis: Axis
    mode: StepMode = StepMode.UNIFORM
    delta_mu: DeltaMu
    target_mu: PositionMu
    master_v_mu_s: VelocityMuS = 0.0
    master_mu: PositionMu = 0.0  # the knob's own position (for the step log), not a command


class _AckTimes(Message):
    """What every step's ack ends with: the slave's times, the force, why (in one line)."""

    WIRE_TAIL: ClassVar[tuple[tuple[str, str], ...]] = (
        ("compensate_ms", "d"),
        ("move_ms", "d"),
        ("total_ms", "d"),
        ("force_n", "o"),
        ("force_age_ms", "o"),
        ("detail", "s"),
    )
    compensate_ms: DurationMs = 0.0
    move_ms: DurationMs = 0.0
    total_ms: DurationMs = 0.0
    force_n: float | None = Field(default=None, ge=-1000.0, le=1000.0)
    force_age_ms: float | None = Field(default=None, ge=0.0)
    detail: Text = ""


class StepAck(_AckTimes):
    """Slave → master, after the drive reported completion (or refused/faulted)."""

    TYPE: ClassVar[int] = 4
    WIRE = (
        ("axis", "B"),
        ("status", "B"),
        ("reason", "B"),
        ("alarm_code", "H"),
        ("cmd_delta_mu", "d"),
        ("sent_delta_mu", "d"),
        ("target_mu", "d"),
        ("slave_before_mu", "d"),
        ("slave_after_mu", "d"),
        *_AckTimes.WIRE_TAIL,
    )
    axis: Axis
    status: AckStatus
    reason: AckReason = AckReason.NONE
    alarm_code: int = Field(default=0, ge=0, le=0xFFFF)
    cmd_delta_mu: DeltaMu
    sent_delta_mu: DeltaMu = 0.0
    target_mu: PositionMu
    slave_before_mu: PositionMu
    slave_after_mu: PositionMu


#: a Step's fields that a Move carries per axis, and their names in the Move
_STEP_PART = ("mode", "delta_mu", "target_mu", "master_v_mu_s", "master_mu")
_MOVE_PART = {
    Axis.TRANSLATION: (
        "translation_mode",
        "translation_delta_mm",
        "translation_target_mm",
        "translation_v_mm_s",
        "master_translation_mm",
    ),
    Axis.ROTATION: (
        "rotation_mode",
        "rotation_delta_deg",
        "rotation_target_deg",
        "rotation_v_deg_s",
        "master_rotation_deg",
    ),
}


class Move(Message):
    """Master → slave: one combined step that moves both axes at once (rotate-on-advance,
    rotate-on-retract). ONE action: one sequence number, one ledger entry, one `MoveAck`; the
    slave checks both parts before either moves (all-or-nothing), starts both drives within one
    bus transaction of each other and acknowledges once both have completed. Each part is what a
    single-axis `Step` of that axis would carry (`part`), in its own unit."""

    TYPE: ClassVar[int] = 21
    WIRE = (
        ("translation_mode", "B"),
        ("translation_delta_mm", "d"),
        ("translation_target_mm", "d"),
        ("translation_v_mm_s", "d"),
        ("master_translation_mm", "d"),
        ("rotation_mode", "B"),
        ("rotation_delta_deg", "d"),
        ("rotation_target_deg", "d"),
        ("rotation_v_deg_s", "d"),
        ("master_rotation_deg", "d"),
    )
    translation_mode: StepMode = StepMode.UNIFORM
    translation_delta_mm: DeltaMu
    translation_target_mm: PositionMu
    translation_v_mm_s: VelocityMuS = 0.0
    master_translation_mm: PositionMu = 0.0
    rotation_mode: StepMode = StepMode.VARYING
    rotation_delta_deg: DeltaMu
    rotation_target_deg: PositionMu
    rotation_v_deg_s: VelocityMuS = 0.0
    master_rotation_deg: PositionMu = 0.0

    @classmethod
    def of(cls, translation: Step, rotation: Step) -> Move:
        """The combined step of two single-axis steps (one of each axis)."""
        if translation.axis is not Axis.TRANSLATION or rotation.axis is not Axis.ROTATION:
            raise ValueError("a Move is one translation step and one rotation step")
        fields: dict[str, Any] = {}
        for step in (translation, rotation):
            names = _MOVE_PART[step.axis]
            fields.update(
                {name: getattr(step, f) for f, name in zip(_STEP_PART, names, strict=True)}
            )
        return cls(**fields)

    def part(self, axis: Axis) -> Step:
        """One axis's part, as the single-axis step it stands for."""
        names = _MOVE_PART[axis]
        return Step(
            axis=axis, **{f: getattr(self, name) for f, name in zip(_STEP_PART, names, strict=True)}
        )

    def parts(self) -> dict[Axis, Step]:
        return {axis: self.part(axis) for axis in (Axis.TRANSLATION, Axis.ROTATION)}


#: a part of a MoveAck: (status, reason, cmd, sent, target, before, after, move_ms) per axis
_PART_WIRE = (
    ("status", "B"),
    ("reason", "B"),
    ("cmd", "d"),
    ("sent", "d"),
    ("target", "d"),
    ("before", "d"),
    ("after", "d"),
    ("move_ms", "d"),
)
_UNIT = {Axis.TRANSLATION: "mm", Axis.ROTATION: "deg"}


def _part_names(axis: Axis) -> dict[str, str]:
    """A part's fields by their generic name: `cmd` → `rotation_cmd_deg`, …"""
    prefix, unit = axis.name.lower(), _UNIT[axis]
    unitless = ("status", "reason", "move_ms")
    return {
        name: f"{prefix}_{name}" if name in unitless else f"{prefix}_{name}_{unit}"
        for name, _code in _PART_WIRE
    }


class MoveAck(_AckTimes):
    """Slave → master: the combined step's one acknowledgement, with each axis's result. The
    top-level `status`/`reason`/`axis` say how the step as a whole ended and which axis that
    concerns (REJECTED: nothing moved on either axis; FAULT: both axes halted, the fault latched
    on `axis`); `move_ms` is the combined motion's time, from the first drive write to both
    completions. `part(axis)` gives each axis's result as the `StepAck` of that axis."""

    TYPE: ClassVar[int] = 22
    WIRE = (
        ("status", "B"),
        ("reason", "B"),
        ("axis", "B"),
        ("alarm_code", "H"),
        *((_part_names(Axis.TRANSLATION)[n], c) for n, c in _PART_WIRE),
        *((_part_names(Axis.ROTATION)[n], c) for n, c in _PART_WIRE),
        *_AckTimes.WIRE_TAIL,
    )
    status: AckStatus
    reason: AckReason = AckReason.NONE
    axis: Axis = Axis.TRANSLATION
    alarm_code: int = Field(default=0, ge=0, le=0xFFFF)
    translation_status: AckStatus
    translation_reason: AckReason = AckReason.NONE
    translation_cmd_mm: DeltaMu
    translation_sent_mm: DeltaMu = 0.0
    translation_target_mm: PositionMu
    translation_before_mm: PositionMu
    translation_after_mm: PositionMu
    translation_move_ms: DurationMs = 0.0
    rotation_status: AckStatus
    rotation_reason: AckReason = AckReason.NONE
    rotation_cmd_deg: DeltaMu
    rotation_sent_deg: DeltaMu = 0.0
    rotation_target_deg: PositionMu
    rotation_before_deg: PositionMu
    rotation_after_deg: PositionMu
    rotation_move_ms: DurationMs = 0.0

    @classmethod
    def of(
        cls,
        parts: dict[Axis, StepAck],
        *,
        status: AckStatus,
        reason: AckReason = AckReason.NONE,
        axis: Axis = Axis.TRANSLATION,
        move_ms: float = 0.0,
        detail: str = "",
    ) -> MoveAck:
        """The ack of a combined step from its parts' acks (their alarm, compensation and
        total times, force: taken from the parts)."""
        fields: dict[str, Any] = {}
        for part_axis, ack in parts.items():
            names = _part_names(part_axis)
            fields.update(
                {
                    names["status"]: ack.status,
                    names["reason"]: ack.reason,
                    names["cmd"]: ack.cmd_delta_mu,
                    names["sent"]: ack.sent_delta_mu,
                    names["target"]: ack.target_mu,
                    names["before"]: ack.slave_before_mu,
                    names["after"]: ack.slave_after_mu,
                    names["move_ms"]: ack.move_ms,
                }
            )
        first = parts[axis]
        return cls(
            status=status,
            reason=reason,
            axis=axis,
            alarm_code=max(ack.alarm_code for ack in parts.values()),
            compensate_ms=sum(ack.compensate_ms for ack in parts.values()),
            move_ms=move_ms,
            total_ms=max(ack.total_ms for ack in parts.values()),
            force_n=first.force_n,
            force_age_ms=first.force_age_ms,
            detail=(detail or first.detail)[:500],
            **fields,
        )

    def part(self, axis: Axis) -> StepAck:
        """One axis's result, as the single-axis ack it stands for."""
        names = _part_names(axis)
        get = self.__getattribute__
        return StepAck(
            axis=axis,
            status=get(names["status"]),
            reason=get(names["reason"]),
            alarm_code=self.alarm_code if axis is self.axis else 0,
            cmd_delta_mu=get(names["cmd"]),
            sent_delta_mu=get(names["sent"]),
            target_mu=get(names["target"]),
            slave_before_mu=get(names["before"]),
            slave_after_mu=get(names["after"]),
            compensate_ms=self.compensate_ms,
            move_ms=get(names["move_ms"]),
            total_ms=self.total_ms,
            force_n=self.force_n,
            force_age_ms=self.force_age_ms,
            detail=self.detail,
        )


class Heartbeat(Message):
    TYPE: ClassVar[int] = 5
    WIRE = (("sent_ns", "Q"),)
    sent_ns: int = Field(ge=0, le=U64_MAX)  # sender's monotonic clock, echoed for RTT


class HeartbeatAck(Message):
    TYPE: ClassVar[int] = 6
    WIRE = (("sent_ns", "Q"), ("busy", "?"), ("fault", "?"))
    sent_ns: int = Field(ge=0, le=U64_MAX)
    busy: bool = False
    fault: bool = False


class Stop(Message):
    """Halt every axis now (operator stop, master shutting down, `rcs stop` as admin)."""

    TYPE: ClassVar[int] = 7
    WIRE = (("reason", "s"),)
    reason: Text = ""


class StatusRequest(Message):
    TYPE: ClassVar[int] = 8


class Status(Message):
    """Slave state for `rcs status`; `extra_json` carries backend statistics (bus, force)."""

    TYPE: ClassVar[int] = 9
    WIRE = (
        ("translation_mm", "d"),
        ("rotation_deg", "d"),
        ("fault_reason", "B"),
        ("alarm_code", "H"),
        ("clamp_closed", "?"),
        ("master_connected", "?"),
        ("steps_done", "Q"),
        ("steps_rejected", "Q"),
        ("steps_fault", "Q"),
        ("steps_replayed", "Q"),
        ("frames_rejected", "Q"),
        ("deadman_trips", "Q"),
        ("uptime_s", "d"),
        ("force_n", "o"),
        ("force_age_ms", "o"),
        ("state", "s"),
        ("model_id", "s"),
        ("fault_detail", "s"),
        ("extra_json", "s"),
    )
    translation_mm: PositionMu
    rotation_deg: PositionMu
    fault_reason: AckReason = AckReason.NONE
    alarm_code: int = Field(default=0, ge=0, le=0xFFFF)
    clamp_closed: bool = True
    master_connected: bool = False
    steps_done: int = Field(default=0, ge=0, le=U64_MAX)
    steps_rejected: int = Field(default=0, ge=0, le=U64_MAX)
    steps_fault: int = Field(default=0, ge=0, le=U64_MAX)
    steps_replayed: int = Field(default=0, ge=0, le=U64_MAX)
    frames_rejected: int = Field(default=0, ge=0, le=U64_MAX)
    deadman_trips: int = Field(default=0, ge=0, le=U64_MAX)
    uptime_s: float = Field(default=0.0, ge=0.0)
    force_n: float | None = Field(default=None, ge=-1000.0, le=1000.0)
    force_age_ms: float | None = Field(default=None, ge=0.0)
    state: Text = ""
    model_id: Text = ""
    fault_detail: Text = ""
    extra_json: Annotated[str, Field(max_length=1500)] = "{}"


class Error(Message):
    """Sent before closing a connection that violated the protocol (or a second master)."""

    TYPE: ClassVar[int] = 10
    WIRE = (("reason", "B"), ("detail", "s"))
    reason: Reason
    detail: Text = ""


class Clamp(Message):
    """Master → slave: open or close the tool clamp. Sequenced and acknowledged like a step."""

    TYPE: ClassVar[int] = 11
    WIRE = (("closed", "?"),)
    closed: bool


class ClampAck(Message):
    TYPE: ClassVar[int] = 12
    WIRE = (("closed", "?"), ("status", "B"), ("reason", "B"), ("detail", "s"))
    closed: bool
    status: AckStatus
    reason: AckReason = AckReason.NONE
    detail: Text = ""


class Reset(Message):
    """Clear a latched drive fault (after the operator has checked the robot). Admin only."""

    TYPE: ClassVar[int] = 13


class ResetAck(Message):
    TYPE: ClassVar[int] = 14
    WIRE = (("ok", "?"), ("detail", "s"))
    ok: bool
    detail: Text = ""


# -- model administration (`rcs calibrate`, `rcs model`) -------------------------------------
# An admin channel: sent on a monitor-role connection; the server refuses them while a master is
# in control, and the server's authorisation applies the admin-role check to them.


class ModelAction(enum.IntEnum):
    QUERY = 0  # the active model, the previous one, the compensation mode, the store's listing
    ACTIVATE = 1  # make a stored model (named by its content id) the axis's compensator
    ROLLBACK = 2  # go back to the axis's model active before its last activation
    SHOW = 3  # one stored model's metadata
    COMPENSATION_OFF = 4  # the next master session runs uncompensated (calibration excitation)
    COMPENSATION_ON = 5  # cancel COMPENSATION_OFF


class ModelCommand(Message):
    """Admin → slave: act on the slave's model store. `model_id` for ACTIVATE and SHOW; `axis`
    is the compensator acted on (a tail field: a translation command is the bytes it was)."""

    TYPE: ClassVar[int] = 15
    WIRE = (("action", "B"), ("model_id", "s"), ("axis", "+B"))
    action: ModelAction
    model_id: Text = ""
    axis: Axis = Axis.TRANSLATION


class ModelCommandAck(Message):
    """Slave → admin. `detail_json` is QUERY's listing or SHOW's metadata (compact JSON)."""

    TYPE: ClassVar[int] = 16
    WIRE = (
        ("action", "B"),
        ("ok", "?"),
        ("compensation_on", "?"),
        ("active_model_id", "s"),
        ("previous_model_id", "s"),
        ("detail", "s"),
        ("detail_json", "s"),
        ("axis", "+B"),
    )
    action: ModelAction
    ok: bool
    compensation_on: bool = True
    active_model_id: Text = ""
    previous_model_id: Text = ""
    detail: Text = ""
    detail_json: Annotated[str, Field(max_length=1400)] = "{}"
    axis: Axis = Axis.TRANSLATION  # the axis the active and previous models are of


#: raw bytes per upload chunk: base64 makes 4/3 of it, within MAX_STRING_BYTES of a string field
UPLOAD_CHUNK_BYTES = 1125


class ModelUpload(Message):
    """Admin → slave: one chunk of a model artefact, in order from offset 0. The slave checks
    the whole file's sha256 and the artefact's own content id before storing it."""

    TYPE: ClassVar[int] = 17
    WIRE = (
        ("offset", "Q"),
        ("total_bytes", "Q"),
        ("model_id", "s"),
        ("sha256", "s"),
        ("chunk_b64", "s"),
        ("meta_json", "s"),
    )
    offset: int = Field(ge=0, le=64 * 2**20)
    total_bytes: int = Field(ge=1, le=64 * 2**20)
    model_id: Annotated[str, Field(max_length=64)]
    sha256: Annotated[str, Field(max_length=64)]  # hex; the slave compares it with its own
    chunk_b64: Annotated[str, Field(max_length=1500)]
    #: the store's metadata for the model (data, date, metrics): in the first frame, whose
    #: chunk is then empty (both at their maximum would not fit one frame)
    meta_json: Annotated[str, Field(max_length=1400)] = "{}"


class ModelUploadAck(Message):
    TYPE: ClassVar[int] = 18
    WIRE = (("ok", "?"), ("received_bytes", "Q"), ("stored", "?"), ("detail", "s"))
    ok: bool
    received_bytes: int = Field(default=0, ge=0, le=U64_MAX)
    stored: bool = False  # the last chunk arrived and the model is in the store
    detail: Text = ""


class DriveAction(enum.IntEnum):
    HOME = 1  # the drive's own return to its home position (AZD-KD: ZHOME)
    ZERO = 2  # the present position becomes `position_mu` and the home (AZD-KD: P-PRESET)
    HOME_PAST_LIMITS = 3  # HOME, allowed to end outside the soft limits (`rcs home --past-limits`)


class DriveCommand(Message):
    """Admin → slave: home or zero one axis's drive (`rcs home`, `rcs zero`); refused while a
    master is in control or an action runs."""

    TYPE: ClassVar[int] = 19
    WIRE = (("axis", "B"), ("action", "B"), ("position_mu", "d"))
    axis: Axis
    action: DriveAction
    position_mu: PositionMu = 0.0


class DriveCommandAck(Message):
    """Slave → admin: what happened, and where the axis is now (measured)."""

    TYPE: ClassVar[int] = 20
    WIRE = (("action", "B"), ("ok", "?"), ("before_mu", "d"), ("after_mu", "d"), ("detail", "s"))
    action: DriveAction
    ok: bool
    before_mu: PositionMu = 0.0
    after_mu: PositionMu = 0.0
    detail: Text = ""


#: admin requests and their replies (the session layer lets them through as control traffic)
ADMIN_REQUESTS = ModelCommand | ModelUpload
ADMIN_REPLIES = ModelCommandAck | ModelUploadAck


MESSAGE_TYPES: dict[int, type[Message]] = {
    cls.TYPE: cls
    for cls in (
        Hello,
        HelloAck,
        Step,
        StepAck,
        Heartbeat,
        HeartbeatAck,
        Stop,
        StatusRequest,
        Status,
        Error,
        Clamp,
        ClampAck,
        Reset,
        ResetAck,
        ModelCommand,
        ModelCommandAck,
        ModelUpload,
        ModelUploadAck,
        DriveCommand,
        DriveCommandAck,
        Move,
        MoveAck,
    )
}

for _cls in MESSAGE_TYPES.values():
    _cls._layout = Layout.compile(
        _cls.WIRE, {name: info.default for name, info in _cls.model_fields.items()}
    )


def message_fields(msg: Message) -> dict[str, Any]:
    """Plain dict of a message (for logs)."""
    return msg.model_dump(mode="json")
