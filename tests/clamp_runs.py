"""The clamp lever's loopback run, shared by the interlock tests (tests/test_clamp_e2e.py with
the simulated clamp, tests/test_clamp_gpio.py with the real clamp code on simulated lines)."""

from __future__ import annotations

from tools.loopback import LoopbackRun


def lever_run(
    backend: str, open_s: float, close_s: float, slave_set: list[str] | None = None
) -> LoopbackRun:
    """One operator stroke to 45 mm (motion source `backend`) that opens the clamp lever from
    `open_s` to `close_s` (script time) and keeps moving meanwhile."""
    return LoopbackRun(
        profile="operator",
        time_scale=5.0,
        seed=1,
        timeout_s=60.0,
        slave_set=list(slave_set or []),
        master_set=[
            f'motion.backend="{backend}"',
            "motion.targets_mm=[45.0]",
            "motion.retract=false",
            "motion.start_delay_s=0.2",
            "motion.reversal_prob=0.0",
            f"motion.clamp_open_s=[[{open_s}, {close_s}]]",
        ],
    )
