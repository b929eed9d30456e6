"""Hidden effects for the analysis tests: physically sensible draws and stated tolerances."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from firmware_shims.world.plant import PlantSpec, make_effect
from firmware_shims.world.plant.generate import generate_steplog
from protocol.steplog import write_steplog

# parameter ranges of a small ball-screw catheter drive (mm, mm/s), and what "recovered" means
RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "scale": {"ratio": (0.02, 0.08)},  # sign drawn separately
    "stiction": {"loss_mm": (0.05, 0.3)},
    "backlash": {"gap_mm": (0.15, 0.6)},
    "step_saturation": {"knee_mm": (2.5, 5.5), "slope": (0.1, 0.4)},
    "velocity_lag": {"knee_mm_s": (12.0, 30.0), "slope_s": (0.01, 0.04)},
    "periodic": {
        "amplitude_mm": (0.06, 0.2),
        "period_mm": (4.0, 20.0),
        "phase_rad": (0.0, 2 * math.pi),
    },
    "ar1": {"phi": (0.3, 0.8)},
    # the physics a catheter drive and its lead screw really show
    "drift": {"ratio_per_m": (0.004, 0.012)},  # sign drawn separately; logs travel ~7 m
    "depth_friction": {"entry_mm": (15.0, 50.0), "loss_mm_per_mm": (0.001, 0.004)},
    "quantisation": {"step_mm": (0.15, 0.5), "phase_mm": (0.0, 1.0)},  # phase: × step
    "carry_over": {"fraction": (0.05, 0.3)},
    "spread": {"step_ratio": (0.005, 0.02), "speed_s": (0.0005, 0.002)},
}
TOLERANCE: dict[str, float] = {  # absolute, except period and grid pitch (relative)
    "ratio": 0.005,
    "loss_mm": 0.02,
    "gap_mm": 0.05,
    "knee_mm": 0.3,
    "slope": 0.03,
    "knee_mm_s": 3.0,
    "slope_s": 0.004,
    "amplitude_mm": 0.02,
    "period_mm": 0.03,
    "phase_rad": 0.3,
    "phi": 0.08,
    "ratio_per_m": 0.0015,
    "entry_mm": 6.0,
    "loss_mm_per_mm": 0.0005,
    "step_mm": 0.005,
    "phase_mm": 0.03,
    "fraction": 0.02,
    "step_ratio": 0.003,
    "speed_s": 0.0004,
}
OLD_NAMES = ("scale", "stiction", "backlash", "step_saturation", "velocity_lag", "periodic", "ar1")
NEW_NAMES = ("drift", "depth_friction", "quantisation", "carry_over", "spread")
NAMES = OLD_NAMES


def draw_effect(name: str, rng: np.random.Generator):
    params = {k: float(rng.uniform(*r)) for k, r in RANGES[name].items()}
    if name == "scale":
        params["ratio"] *= float(rng.choice([-1.0, 1.0]))
    if name == "drift":
        params["ratio_per_m"] *= float(rng.choice([-1.0, 1.0]))
    if name == "quantisation":
        params["phase_mm"] *= params["step_mm"]
    return make_effect(name, **params)


def param_errors(truth, found: dict[str, float]) -> dict[str, float]:
    """Error of each recovered parameter in units of its tolerance (≤ 1 passes)."""
    out = {}
    for k, v in truth.params().items():
        f = found[k]
        if k == "period_mm":
            err = abs(f - v) / v
        elif k == "phase_rad":
            err = abs((f - v + math.pi) % (2 * math.pi) - math.pi)
        elif k == "phase_mm":  # circular modulo the grid's pitch
            q = truth.params()["step_mm"]
            err = abs((f - v + 0.5 * q) % q - 0.5 * q)
        elif k == "step_mm":
            err = abs(f - v) / v
        else:
            err = abs(f - v)
        out[k] = err / TOLERANCE[k]
    return out


def make_log(
    path: Path,
    effects: list,
    seed: int,
    sigma_mm: float = 0.05,
    noise_df: float | None = None,
    n_runs: int = 60,
    steps: int = 30,
) -> None:
    spec = PlantSpec(sigma_mm=sigma_mm, noise_df=noise_df, effects=effects)
    write_steplog(path, generate_steplog(spec, n_runs, steps, seed=seed))


# -- physics outside the library -------------------------------------------------------------------
# Each kind is written here from its own formula, never from the plant library's, so the
# analysis meets a cause it has no name for. `EXPECTED_VARIABLE` is the variable a diagnostic
# must name for it.

OUTSIDE_KINDS = ("resonance", "asymmetric_lead", "logged_load", "momentum")
EXPECTED_VARIABLE = {
    "resonance": {"speed_mm_s"},  # mid-band resonance of the stepper: a loss peaked in speed
    "asymmetric_lead": {"direction", "reversal", "prev_direction"},  # retractions run short
    "logged_load": {"log_force_n"},  # compliance under a load the log records
    "momentum": {"prev_speed_mm_s"},  # the previous move's speed overshoots into this one
}


def outside_log(
    kind: str, n_runs: int, steps: int, seed: int, sigma_mm: float = 0.02
) -> dict[str, np.ndarray]:
    """A step log recorded on physics the library does not have (columns as the daemons
    write them; `force_n` only for `logged_load`)."""
    from firmware_shims.world.plant.generate import generate_motion

    rng = np.random.default_rng(seed)
    m = generate_motion(n_runs, steps, rng)
    u, v = m["u_mm"], m["v_mm_s"]
    a, s = np.abs(u), np.sign(u)
    cols: dict[str, np.ndarray] = {}
    if kind == "resonance":
        loss = 0.15 * np.exp(-(((np.abs(v) - 29.0) / 3.0) ** 2))
        d = s * np.maximum(0.0, a - loss)
    elif kind == "asymmetric_lead":
        d = np.where(u < 0, 0.96 * u, u)
    elif kind == "logged_load":
        force = rng.gamma(2.0, 0.5, u.size)  # newtons at the tip, independent of the motion
        d = s * np.maximum(0.0, a - 0.06 * force)
        cols["force_n"] = force
    elif kind == "move_limit":  # the drive clips every move at 2.5 mm (a travel register)
        d = s * np.minimum(a, 2.5)
    elif kind == "momentum":
        v_prev = np.concatenate([[0.0], v[:-1]])
        v_prev[m["step"] == 0] = 0.0
        d = u + 0.004 * v_prev
    else:
        raise ValueError(kind)
    d = d + sigma_mm * rng.standard_normal(u.size)
    run = m["run"]
    after = np.empty_like(d)
    for r in range(n_runs):
        sel = run == r
        after[sel] = m["start_mm"][r] + np.cumsum(d[sel])
    before = np.where(m["step"] == 0, m["start_mm"][run], np.roll(after, 1))
    dt = a / np.maximum(np.abs(v), 1e-9) + 0.02
    t_after = np.concatenate([np.cumsum(dt[run == r]) for r in range(n_runs)])
    x = np.concatenate([m["start_mm"][r] + np.cumsum(u[run == r]) for r in range(n_runs)])
    return {
        "run": run,
        "step": m["step"],
        "t_s": t_after - dt,
        "master_mm": x,
        "cmd_mm": u,
        "master_v_mm_s": v,
        "sent_mm": u,
        "slave_before_mm": before,
        "slave_after_mm": after,
        **cols,
    }
