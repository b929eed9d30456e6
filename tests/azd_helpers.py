"""The AZD-KD tests' direct-data operation: one move at a speed, accelerating and stopping at one
rate, at full current (the tests vary what they check, not the current or an uneven stop)."""

from __future__ import annotations

from firmware_shims.drive.azd_kd import registers as R


def move_block(
    position_steps: int,
    *,
    speed_hz: int = 1000,
    rate: int = 10000,
    op_type: int = R.OP_ABSOLUTE,
    trigger: int = R.TRIGGER_ALL,
) -> list[int]:
    """The 16 registers of that operation (`rate` in Hz/s, for the start and the stop)."""
    return R.direct_block(
        op_type=op_type,
        position_steps=position_steps,
        speed_hz=speed_hz,
        rate_hz_s=rate,
        stop_rate_hz_s=rate,
        current_permille=1000,
        trigger=trigger,
    )
