"""Step logs with hidden effects, written from `docs/analysis.md` alone (numpy only).

This module must never import the plant (`firmware_shims.world`): it is the analysis's
external referee, a second reading of the documented physics, so that a mistake shared by the
plant and the analysis does not pass unseen. `tests/test_analysis_hidden.py` checks it against
the plant on a few cases. It also holds physics that is in neither (`OUTSIDE`), each from a
formula of its own.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

Params = dict[str, float]


@dataclass(frozen=True)
class Motion:
    """How the operator moves: step sizes and speeds drawn independently, occasional
    retractions, a stroke the carriage stays in."""

    step_mm: tuple[float, float] = (0.5, 8.0)
    speed_mm_s: tuple[float, float] = (2.0, 50.0)
    reversal_prob: float = 0.15
    stroke_mm: tuple[float, float] = (0.0, 120.0)
    overhead_s: float = 0.02
    fixed_step_mm: float | None = None  # one step size only (a loopback-like stroke)
    fixed_speed_mm_s: float | None = None


#: the rotation's motion in degrees (docs/analysis.md, the rotation axis): 2–30° twists at
#: 20–200 °/s over ±2 turns
ROTATION = Motion(step_mm=(2.0, 30.0), speed_mm_s=(20.0, 200.0), stroke_mm=(-720.0, 720.0))
#: each axis's unit in the step log's `unit` column
UNITS = {"translation": "mm", "rotation": "deg"}


@dataclass
class Log:
    """Per-step arrays of one log (flat over runs, steps in order) and each run's start."""

    u: np.ndarray
    v: np.ndarray
    run: np.ndarray  # run index per step
    step: np.ndarray
    t: np.ndarray  # step start, s from the run's start
    dt: np.ndarray  # step duration, s
    start: np.ndarray  # per run: commanded = measured position at its start (if not carried)
    carried: np.ndarray  # per run: continues the previous run's state
    extras: dict[str, np.ndarray] = field(default_factory=dict)


def motion(n_runs: int, steps: int, rng: np.random.Generator, mo: Motion, consecutive: bool) -> Log:
    lo, hi = mo.stroke_mm
    n_chain = 1 if consecutive else n_runs
    per_chain = n_runs * steps if consecutive else steps
    u = np.empty((n_chain, per_chain))
    x = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), n_chain)
    start = x.copy()
    sign = np.where(rng.random(n_chain) < 0.8, 1.0, -1.0)
    for k in range(per_chain):
        flip = rng.random(n_chain) < mo.reversal_prob
        sign = np.where(flip, -sign, sign)
        a = (
            np.full(n_chain, mo.fixed_step_mm)
            if mo.fixed_step_mm is not None
            else rng.uniform(*mo.step_mm, n_chain)
        )
        out = (x + sign * a > hi - 1.0) | (x + sign * a < lo + 1.0)
        sign = np.where(out, -sign, sign)
        u[:, k] = sign * a
        x = x + u[:, k]
    uf = u.ravel()
    n = uf.size
    speed = (
        np.full(n, mo.fixed_speed_mm_s)
        if mo.fixed_speed_mm_s is not None
        else rng.uniform(*mo.speed_mm_s, n)
    )
    v = np.sign(uf) * speed
    run = np.repeat(np.arange(n_runs), steps)
    step = np.tile(np.arange(steps), n_runs)
    dt = np.abs(uf) / np.maximum(speed, 1e-9) + mo.overhead_s
    t = np.zeros(n)
    for r in range(n_runs):
        sel = run == r
        t[sel] = np.cumsum(dt[sel]) - dt[sel]
    carried = np.zeros(n_runs, dtype=bool)
    if consecutive:
        carried[1:] = True
        starts = np.full(n_runs, np.nan)
        starts[0] = start[0]
    else:
        starts = start
    return Log(uf, v, run, step, t, dt, starts, carried)


def _chains(log: Log) -> list[np.ndarray]:
    """Step indices of each chain of runs (a carried run joins the previous run's chain)."""
    out: list[list[int]] = []
    for r in range(int(log.run.max()) + 1):
        idx = np.flatnonzero(log.run == r).tolist()
        if r > 0 and log.carried[r]:
            out[-1].extend(idx)
        else:
            out.append(idx)
    return [np.asarray(c, dtype=np.int64) for c in out]


def response(log: Log, effects: dict[str, Params]) -> np.ndarray:
    """The deterministic motion per step, as docs/analysis.md defines each effect: the grid
    on the commanded position, the per-step effects in the table's order, play on the
    cumulative position, the cyclic lead error after it, then carry-over. A run that is not
    carried starts from rest with the play engaged by its first move."""
    det = np.zeros_like(log.u)
    travel_m = (np.cumsum(np.abs(log.u)) - np.abs(log.u)) * 1e-3  # session travel before
    for idx in _chains(log):
        u = log.u[idx]
        v = np.abs(log.v[idx])
        x0 = float(log.start[log.run[idx[0]]])
        x_after = x0 + np.cumsum(u)
        x_before = x_after - u
        step = u.copy()
        if "quantisation" in effects:
            q, ph = effects["quantisation"]["step_mm"], effects["quantisation"]["phase_mm"]

            def grid(x: np.ndarray, q: float = q, ph: float = ph) -> np.ndarray:
                return ph + q * np.round((x - ph) / q)

            step = grid(x_after) - grid(x_before)
        s = np.sign(u)
        for name in (
            "scale",
            "drift",
            "stiction",
            "depth_friction",
            "step_saturation",
            "velocity_lag",
        ):
            if name not in effects:
                continue
            p = effects[name]
            a = np.abs(step)
            if name == "scale":
                step = (1.0 + p["ratio"]) * step
            elif name == "drift":
                step = (1.0 + p["ratio_per_m"] * travel_m[idx]) * step
            elif name == "stiction":
                step = s * np.maximum(0.0, a - p["loss_mm"])
            elif name == "depth_friction":
                loss = p["loss_mm_per_mm"] * np.maximum(0.0, x_before - p["entry_mm"])
                step = s * np.maximum(0.0, a - loss)
            elif name == "step_saturation":
                step = s * (a - p["slope"] * np.maximum(0.0, a - p["knee_mm"]))
            elif name == "velocity_lag":
                step = s * np.maximum(0.0, a - p["slope_s"] * np.maximum(0.0, v - p["knee_mm_s"]))
        y = x0 + np.concatenate([[0.0], np.cumsum(step)])
        if "backlash" in effects:
            h = 0.5 * effects["backlash"]["gap_mm"]
            nz = np.flatnonzero(u != 0)
            first = float(np.sign(u[nz[0]])) if nz.size else 1.0
            z = np.empty_like(y)
            z[0] = y[0] - first * h
            for i in range(1, y.size):
                z[i] = min(max(z[i - 1], y[i] - h), y[i] + h)
            y = z
        if "periodic" in effects:
            p = effects["periodic"]
            y = y + p["amplitude_mm"] * np.sin(2 * np.pi * y / p["period_mm"] + p["phase_rad"])
        m = np.diff(y)
        m[u == 0] = 0.0
        if "carry_over" in effects:
            f = effects["carry_over"]["fraction"]
            out = np.zeros_like(m)
            last = 0.0
            for i in range(m.size):
                if u[i] == 0:
                    continue
                out[i] = (1.0 - f) * m[i] + f * last
                last = m[i]
            m = out
        det[idx] = m
    return det


def noise(
    log: Log,
    effects: dict[str, Params],
    sigma_mm: float,
    rng: np.random.Generator,
    df: float | None = None,
) -> np.ndarray:
    """Innovations of scale sigma (+ spread), Student-t with `df`, ar1 within each chain."""
    scale = np.full(log.u.size, sigma_mm)
    if "spread" in effects:
        p = effects["spread"]
        scale = scale + p["step_ratio"] * np.abs(log.u) + p["speed_s"] * np.abs(log.v)
    z = rng.standard_normal(log.u.size) if df is None else rng.standard_t(df, log.u.size)
    eta = np.where(log.u != 0, scale * z, 0.0)
    phi = effects.get("ar1", {}).get("phi", 0.0)
    if not phi:
        return eta
    e = np.zeros_like(eta)
    for idx in _chains(log):
        prev = 0.0
        for i in idx:
            prev = phi * prev + eta[i]
            e[i] = prev if log.u[i] != 0 else 0.0
    return e


def columns(
    log: Log, d: np.ndarray, labels: str = "r{:02d}", axis: str | None = None
) -> dict[str, np.ndarray]:
    """The step log's columns (protocol/steplog.py): measured positions chain through
    carried runs, run labels as strings; with `axis`, the axis columns of its rows (the
    value columns in its machine unit)."""
    after = np.empty_like(d)
    before = np.empty_like(d)
    master = np.empty_like(d)
    for idx in _chains(log):
        x0 = float(log.start[log.run[idx[0]]])
        after[idx] = x0 + np.cumsum(d[idx])
        before[idx] = after[idx] - d[idx]
        master[idx] = x0 + np.cumsum(log.u[idx])
    out = {
        "run": np.array([labels.format(int(r)) for r in log.run]),
        "step": log.step,
        "t_s": log.t,
        "master_mm": master,
        "cmd_mm": log.u,
        "master_v_mm_s": log.v,
        "sent_mm": log.u,
        "slave_before_mm": before,
        "slave_after_mm": after,
    }
    out.update(log.extras)
    if axis is not None:
        n = log.u.size
        out |= {
            "axis": np.full(n, axis),
            "unit": np.full(n, UNITS[axis]),
            "combined": np.zeros(n, dtype=np.int64),
        }
    return out


# -- physics in neither library: each from a formula of its own ----------------------------------


def _per_chain(log: Log, fn: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    d = np.zeros_like(log.u)
    for idx in _chains(log):
        d[idx] = fn(idx)
    return d


def _hysteresis(log: Log, rng: np.random.Generator) -> np.ndarray:
    """Smooth hysteresis: after a reversal the output lags the input by up to 0.25 mm, the lag
    building up as 1 − exp(−distance/2 mm) (no dead band: a loop, not a play)."""

    def f(idx: np.ndarray) -> np.ndarray:
        u = log.u[idx]
        out = np.empty_like(u)
        lag, prev_s = 0.0, 0.0
        for i, ui in enumerate(u):
            s = float(np.sign(ui))
            target = -s * 0.25
            new = target + (lag - target) * np.exp(-abs(ui) / 2.0)
            out[i] = ui + (new - lag)
            lag, prev_s = new, s or prev_s
        return out

    return _per_chain(log, f)


def _direction_lead(log: Log, rng: np.random.Generator) -> np.ndarray:
    """A lead 2.5 % long forward and 1.5 % short retracting."""
    return np.where(log.u > 0, 1.025 * log.u, 0.985 * log.u)


def _missed_steps(log: Log, rng: np.random.Generator) -> np.ndarray:
    """Rare missed steps: one move in 40 loses 0.4–0.8 mm, the rest are exact."""
    hit = rng.random(log.u.size) < 0.025
    loss = np.where(hit, rng.uniform(0.4, 0.8, log.u.size), 0.0)
    return np.sign(log.u) * np.maximum(0.0, np.abs(log.u) - loss)


def _speed_limit(log: Log, rng: np.random.Generator) -> np.ndarray:
    """A drive limited to 22 mm/s given the move's time: it covers |u|·22/|v| when faster."""
    return log.u * np.minimum(1.0, 22.0 / np.maximum(np.abs(log.v), 1e-9))


def _saturating_drift(log: Log, rng: np.random.Generator) -> np.ndarray:
    """A screw that warms up: lead error −3 % · (1 − exp(−travel / 1.5 m))."""
    travel_m = (np.cumsum(np.abs(log.u)) - np.abs(log.u)) * 1e-3
    return log.u * (1.0 - 0.03 * (1.0 - np.exp(-travel_m / 1.5)))


def _tip_lag(log: Log, rng: np.random.Generator) -> np.ndarray:
    """A tip that follows the carriage with a 0.08 s time constant in real time: the position
    measured at the step's end has covered 1 − exp(−dt/τ) of what remained."""

    def f(idx: np.ndarray) -> np.ndarray:
        u, dt = log.u[idx], log.dt[idx]
        cmd, tip = 0.0, 0.0
        out = np.empty_like(u)
        for i in range(u.size):
            cmd += u[i]
            new = cmd + (tip - cmd) * np.exp(-dt[i] / 0.08)
            out[i] = new - tip
            tip = new
        return out

    return _per_chain(log, f)


def _truncate_grid(log: Log, rng: np.random.Generator) -> np.ndarray:
    """Each move truncated to a whole number of 0.25 mm (a controller that drops the rest)."""
    return np.sign(log.u) * 0.25 * np.floor(np.abs(log.u) / 0.25)


def _accel_slip(log: Log, rng: np.random.Generator) -> np.ndarray:
    """Slip under acceleration: a loss of 0.006 s · |change of speed| from the previous move."""

    def f(idx: np.ndarray) -> np.ndarray:
        v = np.abs(log.v[idx])
        dv = np.abs(np.diff(np.concatenate([[0.0], v])))
        u = log.u[idx]
        return np.sign(u) * np.maximum(0.0, np.abs(u) - 0.006 * dv)

    return _per_chain(log, f)


def _step_resonance(log: Log, rng: np.random.Generator) -> np.ndarray:
    """A loss peaked at 4 mm steps (a resonance of the step's duration in the drive)."""
    a = np.abs(log.u)
    return np.sign(log.u) * (a - 0.15 * np.exp(-(((a - 4.0) / 0.6) ** 2)))


def _tight_spot(log: Log, rng: np.random.Generator) -> np.ndarray:
    """A tight spot in the vessel: moves that start between 55 and 65 mm lose 0.15 mm."""

    def f(idx: np.ndarray) -> np.ndarray:
        x0 = float(log.start[log.run[idx[0]]])
        u = log.u[idx]
        xb = x0 + np.cumsum(u) - u
        inside = (xb > 55.0) & (xb < 65.0)
        return np.sign(u) * np.maximum(0.0, np.abs(u) - np.where(inside, 0.15, 0.0))

    return _per_chain(log, f)


def _warm_up(log: Log, rng: np.random.Generator) -> np.ndarray:
    """A loss that fades over each run's first seconds: 0.2 mm · exp(−t / 1.5 s)."""
    return np.sign(log.u) * np.maximum(0.0, np.abs(log.u) - 0.2 * np.exp(-log.t / 1.5))


def _square_lead(log: Log, rng: np.random.Generator) -> np.ndarray:
    """A lead error growing with the step: d = u·(1 − 0.01·|u|) (no knee)."""
    return log.u * (1.0 - 0.01 * np.abs(log.u))


#: physics outside the library: kind → (deterministic motion, effects that are an honest
#: approximation of it and may be named beside `unexplained`)
OUTSIDE: dict[str, tuple[Callable[[Log, np.random.Generator], np.ndarray], frozenset[str]]] = {
    "hysteresis": (_hysteresis, frozenset({"backlash", "carry_over"})),
    "direction_lead": (_direction_lead, frozenset({"scale"})),
    "missed_steps": (_missed_steps, frozenset()),
    "speed_limit": (_speed_limit, frozenset({"velocity_lag"})),
    "saturating_drift": (_saturating_drift, frozenset({"scale", "drift"})),
    "tip_lag": (_tip_lag, frozenset({"carry_over", "velocity_lag"})),
    "truncate_grid": (_truncate_grid, frozenset({"stiction", "quantisation"})),
    "accel_slip": (_accel_slip, frozenset({"velocity_lag", "stiction"})),
    "step_resonance": (_step_resonance, frozenset()),
    "tight_spot": (_tight_spot, frozenset({"depth_friction"})),
    "warm_up": (_warm_up, frozenset({"stiction"})),
    "square_lead": (_square_lead, frozenset({"step_saturation", "scale"})),
}


def generate(
    effects: dict[str, Params],
    sigma_mm: float,
    n_runs: int,
    steps: int,
    seed: int,
    *,
    consecutive: bool = False,
    mo: Motion = Motion(),
    df: float | None = None,
    outside: str | None = None,
    labels: str = "r{:02d}",
    axis: str | None = None,
) -> dict[str, np.ndarray]:
    """Columns of a step log recorded on `effects` (or on the `outside` kind of physics, with
    `effects` as far as they are noise: ar1, spread); `axis`: rows of that axis, every value
    in its machine unit (the physics is the same in degrees)."""
    rng = np.random.default_rng(seed)
    log = motion(n_runs, steps, rng, mo, consecutive)
    det = OUTSIDE[outside][0](log, rng) if outside else response(log, effects)
    det = np.where(log.u != 0, det, 0.0)
    d = det + noise(log, effects, sigma_mm, rng, df)
    return columns(log, d, labels, axis)
