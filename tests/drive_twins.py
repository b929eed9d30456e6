"""Where a plant's own simulator puts the carriage after each of a drive's moves: what both
simulated drives (SimDrive, the register-level AZD-KD simulator) must agree with."""

from __future__ import annotations

from collections.abc import Sequence

from firmware_shims.world.plant import PlantSpec


def expected_positions(
    spec: PlantSpec, seed: int, start: float, moves: Sequence[tuple[float, float]], q: float
) -> tuple[list[float], list[float]]:
    """After each (step, speed) of `moves` from `start`: the carriage of the plant's simulator
    fed the commanded steps (SimDrive's), and fed the steps of a motor of step `q` with the
    position read back in whole steps (the AZD-KD simulator's)."""
    ref, grid = spec.simulator(seed), spec.simulator(seed)
    ref.reset(start)
    grid.reset(start)
    target, steps, carriage = start, round(start / q), start
    expect, expect_grid = [], []
    for d, v in moves:
        target += d
        expect.append(ref.position_mm + ref.step(d, v))
        new = round(target / q)
        carriage += grid.step((new - steps) * q, v)
        steps = new
        expect_grid.append(round(carriage / q) * q)
    return expect, expect_grid
