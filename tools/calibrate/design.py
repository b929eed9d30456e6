"""The excitation: a designed experiment that spreads what the master can produce over the
robot, within a step budget (default 2,000 steps, against the paper's 7,500).

Blocks of consecutive steps, shuffled (seeded):

    uniform  runs of equal steps (the paper's data: windows of three equal steps), sizes on a
             grid from 1 mm to the slave's largest step, one speed per block
    varying  sizes drawn from 1 mm to the largest step, speeds from 1 to 30 mm/s per step, a
             third repeating the previous step, occasional reversals (an operator's correction)
    fine     the operator's increments: 0.5–5 mm at 4–16 mm/s (the in-RCS validation's range),
             a fifth of them 0.02–0.5 mm (the short last step of a stroke, a trim)

A tenth of the steps are followed by a dwell of 0.2–2 s. The excitation opens with a speed
probe (`probe_block`): a 4 mm step at each of six speeds from 3 to 30 mm/s, each followed by a
slow 1 mm settling step, so that a drive that caps its speed shows it in the first runs — what
a capped step could not finish in its time lands in the settling step after it. From it
(`SpeedPlan.from_probe`) every later step whose unfinished part would exceed `LATE_MAX_MM` is
played slower (the drive faults a step that ends more than its tolerance, 5 mm, off), and the
report says how many. Direction is decided while it runs,
from the measured position: a stroke goes one way until its next step would leave the soft
limits less a margin, then the next run goes back, so the whole stroke is covered in both
directions without ever being refused. Each run begins with a short unrecorded take-up move
in its direction (`TAKE_UP_MM`), so a run's first step, like the validation's, starts with the
play taken up in its own direction. A stroke is recorded as runs of at most `SEGMENT_STEPS`
steps, each begun by such a take-up: the analysis takes a run's commanded position from its
measured start, and on a robot that loses motion every step (0.1 mm of stiction) a position
chained over a whole stroke (~30 steps) is millimetres off where the carriage is — half a
6 mm lead, which hides a cyclic lead error that acts at the carriage's position. What the
design asked for (block, size, speed, dwell) is recorded beside each step.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_shims.drive.sim import move_time_s

SPEED_MM_S = (1.0, 30.0)
FINE_STEP_MM = (0.5, 5.0)
TINY_STEP_MM = (0.02, 0.5)
TINY_P = 0.2
FINE_SPEED_MM_S = (4.0, 16.0)
BLOCK_SHARE = {"uniform": 0.3, "varying": 0.45, "fine": 0.25}
BLOCK_STEPS = (6, 24)
REPEAT_P = 1 / 3
REVERSE_P = 0.06
DWELL_P = 0.1
DWELL_S = (0.2, 2.0)
MARGIN_MM = 0.6
#: the unrecorded move that starts each run: takes up backlash, and smooth (Dahl) hysteresis
#: to a sixth (0.5 mm left a third of a lag taken up over 0.5 mm to the run's first step)
TAKE_UP_MM = 0.9
#: the most steps a run records before the next take-up starts a new one (the analysis anchors
#: each run's commanded position at its measured start)
SEGMENT_STEPS = 10
#: the speed probe: a PROBE_MM step at each speed, between slow SETTLE_MM steps
PROBE_MM = 4.0
PROBE_SPEEDS_MM_S = (3.0, 5.0, 8.0, 12.0, 18.0, 30.0)
SETTLE_MM = 1.0
SETTLE_V_MM_S = 2.0
#: a probe step is capped when its settling step moves this much more than the first one
LATE_SEEN_MM = 0.1
#: the most of a step the plan lets land in the next step (a fifth of the drive's tolerance)
LATE_MAX_MM = 1.0
#: per-step cost beyond the motion on the real link (three Modbus RTU transactions, the ack)
STEP_OVERHEAD_S = 0.02
ACCEL_MM_S2 = 200.0  # the simulated drive's; the EAS4's own is set in the AZD-KD


@dataclass(frozen=True)
class Limits:
    min_mm: float
    max_mm: float
    max_step_mm: float
    max_speed_mm_s: float


@dataclass(frozen=True)
class DesignedStep:
    size_mm: float  # positive; the sign is the run's direction
    v_mm_s: float  # positive
    reverse: bool  # turn round before this step (within the run)
    dwell_s: float  # pause after the step
    block: str


@dataclass(frozen=True)
class Design:
    steps: list[DesignedStep]
    limits: Limits
    seed: int

    @property
    def n(self) -> int:
        return len(self.steps)

    def real_time_s(self) -> float:
        """How long the excitation takes on the real robot at the designed speeds."""
        return sum(
            move_time_s(s.size_mm, s.v_mm_s, ACCEL_MM_S2) + s.dwell_s + STEP_OVERHEAD_S
            for s in self.steps
        )

    def summary(self) -> dict[str, float | int | dict[str, int]]:
        sizes = np.array([s.size_mm for s in self.steps])
        speeds = np.array([s.v_mm_s for s in self.steps])
        return {
            "steps_n": self.n,
            "size_mm_min": float(sizes.min()),
            "size_mm_max": float(sizes.max()),
            "speed_mm_s_min": float(speeds.min()),
            "speed_mm_s_max": float(speeds.max()),
            "reversals_n": int(sum(s.reverse for s in self.steps)),
            "dwells_n": int(sum(s.dwell_s > 0 for s in self.steps)),
            "blocks": {
                b: int(sum(s.block == b for s in self.steps)) for b in ("probe", *BLOCK_SHARE)
            },
            "real_time_s": round(self.real_time_s(), 1),
        }


def probe_block(limits: Limits) -> list[DesignedStep]:
    """The speed probe: settle, then (probe, settle) at each speed the slave allows."""
    settle = DesignedStep(SETTLE_MM, SETTLE_V_MM_S, False, 0.0, "probe")
    out = [settle]
    for v in PROBE_SPEEDS_MM_S:
        if v <= limits.max_speed_mm_s:
            out += [DesignedStep(min(PROBE_MM, limits.max_step_mm), v, False, 0.0, "probe"), settle]
    return out


def excitation(
    budget_n: int, limits: Limits, seed: int = 0, *, probe_speeds: bool = True
) -> Design:
    """The probe (when the budget is at least four times its length, and `probe_speeds`: a
    caller that plans no speeds from it leaves it out), then the shuffled blocks, `budget_n`
    steps in all (the blocks drawn for the whole budget, so a budget draws the same blocks
    with or without the probe: its steps come off the end)."""
    if budget_n < 1:
        raise ValueError("the step budget must be at least 1")
    probe = probe_block(limits) if probe_speeds else []
    if budget_n < 4 * len(probe):
        probe = []
    rng = np.random.default_rng(seed)
    top = max(1.0, limits.max_step_mm)
    v_hi = min(SPEED_MM_S[1], limits.max_speed_mm_s)
    grid = [s for s in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0) if s <= top] or [top]
    blocks: list[list[DesignedStep]] = []
    for kind, share in BLOCK_SHARE.items():
        left = round(share * budget_n)
        while left > 0:
            n = min(left, int(rng.integers(*BLOCK_STEPS, endpoint=True)))
            blocks.append(_block(kind, n, rng, grid, top, v_hi))
            left -= n
    order = rng.permutation(len(blocks))
    steps = [s for i in order for s in blocks[i]]
    return Design((probe + steps)[:budget_n], limits, seed)


def _dwell(rng: np.random.Generator) -> float:
    return float(rng.uniform(*DWELL_S)) if rng.random() < DWELL_P else 0.0


def _block(
    kind: str, n: int, rng: np.random.Generator, grid: list[float], top: float, v_hi: float
) -> list[DesignedStep]:
    out: list[DesignedStep] = []
    if kind == "uniform":
        size, v = float(rng.choice(grid)), float(rng.uniform(SPEED_MM_S[0], v_hi))
        return [DesignedStep(size, v, False, _dwell(rng), kind) for _ in range(n)]
    for _ in range(n):
        if kind == "fine":
            tiny = rng.random() < TINY_P  # the last, partial step of a stroke; a trim
            size = float(rng.uniform(*(TINY_STEP_MM if tiny else FINE_STEP_MM)))
            v = float(rng.uniform(FINE_SPEED_MM_S[0], min(FINE_SPEED_MM_S[1], v_hi)))
            out.append(DesignedStep(size, v, False, _dwell(rng), kind))
            continue
        if out and rng.random() < REPEAT_P:
            size, v = out[-1].size_mm, out[-1].v_mm_s
        else:
            size = float(rng.uniform(1.0, top))
            v = float(rng.uniform(SPEED_MM_S[0], v_hi))
        out.append(DesignedStep(size, v, bool(out) and rng.random() < REVERSE_P, _dwell(rng), kind))
    return out


class Director:
    """Decides each step's direction from the measured position: keeps a run going one way
    until the next step would leave the limits (less a margin), then starts the next run."""

    def __init__(self, limits: Limits, position_mm: float) -> None:
        self.lo = limits.min_mm + MARGIN_MM
        self.hi = limits.max_mm - MARGIN_MM
        mid = 0.5 * (self.lo + self.hi)
        self.sign = 1.0 if position_mm <= mid else -1.0
        self.run = 0

    def direction(
        self, step: DesignedStep, position_mm: float, commanded_mm: float | None = None
    ) -> tuple[float, bool]:
        """(signed size, whether a new run starts with this step)."""
        if step.reverse:
            self.sign = -self.sign
        new_run = False
        end = self._ahead(position_mm, commanded_mm) + self.sign * step.size_mm
        if (self.sign > 0 and end > self.hi) or (self.sign < 0 and end < self.lo):
            self.sign = -self.sign
            self.run += 1
            new_run = True
        return self.fit(step.size_mm, position_mm, commanded_mm), new_run

    def fit(self, size_mm: float, position_mm: float, commanded_mm: float | None = None) -> float:
        """The signed step, shortened if it is longer than the room left that way."""
        ahead = self._ahead(position_mm, commanded_mm)
        room = (self.hi - ahead) if self.sign > 0 else (ahead - self.lo)
        return self.sign * min(size_mm, max(0.0, math.floor(room * 100) / 100))

    def _ahead(self, position_mm: float, commanded_mm: float | None) -> float:
        """Of the measured and the slave's commanded position, the one nearer the limit this
        run heads for: the slave refuses a step that takes either past its soft limit (on a
        robot that loses motion they part by millimetres)."""
        if commanded_mm is None:
            return position_mm
        return max(position_mm, commanded_mm) if self.sign > 0 else min(position_mm, commanded_mm)


@dataclass(frozen=True)
class ProbeStep:
    """One recorded step of the probe: what was sent, at what speed, what it moved."""

    sent_mm: float
    v_mm_s: float
    moved_mm: float
    run: int


@dataclass(frozen=True)
class SpeedPlan:
    """What the probe measured of a drive that caps its speed: a step `s` at `v` finishes
    min(s, cap·(s/v + dwell)) in its time, the rest lands in the next step. No cap seen:
    `cap_mm_s` is inf and every step keeps its speed."""

    cap_mm_s: float = math.inf
    dwell_s: float = 0.0
    #: (probe speed, what of its step landed late) per probe step
    late_mm: tuple[tuple[float, float], ...] = ()

    @classmethod
    def from_probe(cls, steps: list[ProbeStep]) -> SpeedPlan:
        """From the probe as recorded: each probe step's late part is what its settling step
        moved beyond the first settling step (both 1 mm at 2 mm/s, so the library's losses are
        the same in both); a cap and dwell are fitted to the steps it left late."""
        settles = [s for s in steps if s.v_mm_s == SETTLE_V_MM_S]
        if not settles:
            return cls()
        base = abs(settles[0].moved_mm)
        seen: list[tuple[float, float]] = []
        points: list[tuple[float, float]] = []  # (time of the step, what it finished)
        for a, b in itertools.pairwise(steps):
            if a.v_mm_s == SETTLE_V_MM_S or b.v_mm_s != SETTLE_V_MM_S or a.run != b.run:
                continue
            late = abs(b.moved_mm) - base
            seen.append((a.v_mm_s, round(late, 4)))
            if late > LATE_SEEN_MM:
                points.append((abs(a.sent_mm) / a.v_mm_s, abs(a.sent_mm) - late))
        if not points:
            return cls(late_mm=tuple(seen))
        t = np.array([p[0] for p in points])
        done = np.array([p[1] for p in points])
        cap, dwell = float(np.min(done / t)), 0.0
        if len(points) > 1 and np.ptp(t) > 0:
            slope, icept = np.polyfit(t, done, 1)
            if slope > 0:
                cap, dwell = float(slope), max(0.0, float(icept / slope))
        return cls(cap, dwell, tuple(seen))

    @property
    def capped(self) -> bool:
        return math.isfinite(self.cap_mm_s)

    def late_of(self, size_mm: float, v_mm_s: float) -> float:
        """What of a step `size_mm` at `v_mm_s` the drive leaves to land in the next step."""
        s = abs(size_mm)
        return max(0.0, s - self.cap_mm_s * (s / v_mm_s + self.dwell_s))

    def speed(self, size_mm: float, v_mm_s: float) -> float:
        """`v_mm_s`, or slower where the step would leave more than `LATE_MAX_MM` late."""
        s = abs(size_mm)
        if not self.capped or self.late_of(s, v_mm_s) <= LATE_MAX_MM:
            return v_mm_s
        need_s = (s - LATE_MAX_MM) / self.cap_mm_s - self.dwell_s  # the time it must be given
        return min(v_mm_s, s / need_s) if need_s > 0 else v_mm_s

    def summary(self, slowed_n: int) -> dict[str, object]:
        return {
            "cap_mm_s": self.cap_mm_s if self.capped else None,
            "dwell_s": round(self.dwell_s, 4),
            "late_max_mm": LATE_MAX_MM,
            "slowed_n": slowed_n,
            "probe_late_mm": [list(p) for p in self.late_mm],
        }


def speed_note(speed: dict[str, Any]) -> str:
    """One line on what the speed probe found (the report and the console say it)."""
    if speed.get("cap_mm_s") is None:
        return "the speed probe found no cap on the drive's speed: the design's speeds were played"
    return (
        f"the speed probe found the drive capped near {speed['cap_mm_s']:.1f} mm/s "
        f"({speed['dwell_s'] * 1e3:.0f} ms more to finish a step): {speed['slowed_n']} steps "
        f"played slower than designed, so that none leaves more than {speed['late_max_mm']:g} mm "
        "to land in the next step"
    )
