"""Which side of the motor's own sensor each physical effect of the simulated world lies on.

The AZD-KD's feedback register (0x00CC) is read from the ABZO sensor on the motor shaft. An
effect BEFORE that sensor moves the shaft itself, so the register shows it; an effect AFTER it
lies in the mechanism between the shaft and the carriage (coupling, screw, slide, catheter),
which only an external scale on the carriage sees. The AZ is closed-loop: its shaft ends on
its step grid where it was told, within its settling band, or the drive alarms. So a silent
shortfall of a step is the mechanism's, never the shaft's. Each effect's class declares its
side (`after_motor_sensor`, the mechanism unless it says otherwise); the reasons:

    before   quantisation (the drive's step grid), the per-step noise (sigma_mm, noise_df,
             ar1, spread: the actuator's settling band, the paper's "±0.02 mm accuracy" of the
             actuator as its encoders read it), speed_limit (the drive's own speed cap: the
             shaft is late), missed_steps (the shaft slipped: the encoder on it sees that)
    after    scale, drift, warmup_drift, direction_lead, periodic (the screw's lead and its
             errors), backlash (coupling play), stiction, depth_friction (friction in the
             screw and the catheter), step_saturation, velocity_lag, accel_slip (large, fast
             or hard-accelerated steps that the mechanism loses), carry_over (the load still
             settling), dahl_hysteresis (the drive train's hysteresis)

`FeedbackSees` chooses what a simulated drive's feedback register reports: "carriage" (the
default: every effect, as every loopback figure of this project was made) or "motor" (the real
robot: the before-sensor effects alone). `MotorSide` keeps that second position beside a
plant simulator: a twin of the before-sensor physics fed the same steps with the same seed (so
the same noise), whose difference from the carriage is the mechanism's lost motion.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from firmware_shims.world.plant import PlantSpec

Side = Literal["before", "after"]
FeedbackSees = Literal["carriage", "motor"]


def sides() -> dict[str, Side]:
    """Every effect of the plant file (`effects` by name, `world` by kind) → its side of the
    sensor, as each effect's class declares it (`after_motor_sensor`)."""
    from firmware_shims.world.plant.effects import EFFECT_TYPES
    from firmware_shims.world.reality import WORLD_TYPES

    classes = {**EFFECT_TYPES, **WORLD_TYPES}
    return {n: "after" if c.after_motor_sensor else "before" for n, c in classes.items()}


def motor_plant(spec: PlantSpec) -> PlantSpec:
    """The plant the motor's sensor sees: `spec` with only its before-sensor effects (the
    noise, `sigma_mm` and `noise_df`, is kept: it lies before the sensor)."""
    side = sides()
    effects = [e for e in spec.effects if side[e.name] == "before"]
    world = [w for w in spec.world if side[str(w.get("kind"))] == "before"]
    return spec.model_copy(update={"effects": effects, "world": world})


class MotorSide:
    """The lost motion between the motor's sensor and the carriage, step by step. With
    `feedback_sees="carriage"` there is none (the register reads the carriage, as before)."""

    def __init__(self, spec: PlantSpec, seed: int | None, feedback_sees: FeedbackSees) -> None:
        self.twin: Any = None
        if feedback_sees == "motor":
            self.twin = motor_plant(spec).simulator(seed)

    def step(self, u_mm: float, v_mm_s: float, carriage_d_mm: float) -> float:
        """The mechanism's lost motion in a step whose carriage moved `carriage_d_mm`
        (carriage minus motor displacement)."""
        if self.twin is None:
            return 0.0
        return carriage_d_mm - float(self.twin.step(u_mm, v_mm_s))

    def reset(self, motor_mm: float) -> None:
        """The drive stopped and its command followed the shaft (a halt, STOP, a preset)."""
        if self.twin is not None:
            self.twin.reset(motor_mm)

    def follow(self, command_mm: float) -> None:
        """The drive's command was rewritten (an interrupted move): the twin's with it."""
        if self.twin is not None:
            self.twin.command_mm = command_mm
