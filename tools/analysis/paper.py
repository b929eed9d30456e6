"""`rcs analyze --paper`: what the paper's in-silico model gets wrong against the paper's own
measurements, the cause, and the calibrated reference robot.

The paper's simulation (Eq. 5) moves the slave by `u + σ·N(0, 1)`: zero mean, independent of
step size and speed. Its measurements say otherwise: the slave always falls short, by a steady
~11–20 % of the distance (Table 1), small steps track and large ones fall short (uniform-step
observations), and prediction errors are far from Gaussian (Table 2). The calibration fits a
plant with step saturation above 3 mm and velocity lag above 16 mm/s, driven by a simple
operator hand model (a novice moves faster over short distances), to Table 1 by simulated
moments, and scores both models on distances held out of the fit.

Why the split between the two effects is fixed, not fitted: with a step cycle of T ≈ 0.2 s
(the paper's step-then-ack rule) a 3 mm step *is* a 15 mm/s move, so the paper's two thresholds
are one threshold seen twice and its published numbers cannot tell the effects apart. A
real step log with independent step sizes and speeds can (`rcs analyze STEPLOG.csv`).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict
from scipy import stats
from scipy.optimize import minimize

from firmware_shims.world.plant import PlantSpec, make_effect
from firmware_shims.world.plant.vector import per_step

DATA_PATH = Path(__file__).resolve().parents[1] / "data" / "paper_measurements.json"
CYCLE_S = 0.2  # step-then-ack cycle of the operator model: a step is the hand's travel in it
KNEE_MM = 3.0  # "smooth tracking for steps <= 3 mm"
KNEE_MM_S = 16.0  # "16 mm/s or below keeps the position error minimal"
SIGMA_MM = 0.02 / 3.0  # actuator accuracy ±0.02 mm (EAS4RXE015) taken as 3 sigma
TRIALS = 5  # per distance in Table 1
GAUSS_RATIO = math.sqrt(2.0 / math.pi)


def load_measurements(path: Path = DATA_PATH) -> dict[str, Any]:
    return json.loads(path.read_text(encoding="utf-8"))


@dataclass(frozen=True)
class Table1:
    distance_mm: np.ndarray
    mean_mm: np.ndarray
    std_mm: np.ndarray

    @classmethod
    def of(cls, m: dict[str, Any]) -> Table1:
        rows = np.array(m["table1_operator_hand_motion"]["rows"], dtype=float)
        return cls(rows[:, 0], rows[:, 1], rows[:, 2])

    def take(self, idx: np.ndarray) -> Table1:
        return Table1(self.distance_mm[idx], self.mean_mm[idx], self.std_mm[idx])


@dataclass(frozen=True)
class Operator:
    """Hand-motion model: per-trial speed factor, speed falling with distance, step = v·T."""

    v30_mm_s: float  # mean hand speed for a 30 mm stroke
    beta: float  # speed ∝ (D/30)^−beta: a novice moves faster over short distances
    trial_sd: float  # log-sd of the per-trial speed factor (trial-to-trial spread)
    step_sd: float = 0.3  # log-sd of the per-step speed jitter


def _effects(a: float) -> list:
    """The calibrated plant's effects for one loss coefficient `a` (split evenly, see above)."""
    return [
        make_effect("step_saturation", knee_mm=KNEE_MM, slope=float(a)),
        make_effect("velocity_lag", knee_mm_s=KNEE_MM_S, slope_s=float(a * CYCLE_S)),
    ]


def hand_trials(
    distance_mm: float, op: Operator, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) of `n` strokes of `distance_mm` (NaN-padded to a common number of steps)."""
    c = np.exp(op.trial_sd * rng.standard_normal(n))
    vbar = op.v30_mm_s * (distance_mm / 30.0) ** (-op.beta)
    # enough steps for the slowest trial (more are drawn only if some stroke is unfinished)
    width = int(min(2000, 1.5 * distance_mm / (vbar * CYCLE_S * c.min()) + 8))
    while True:
        v = (
            vbar
            * c[:, None]
            * np.exp(op.step_sd * rng.standard_normal((n, width)) - 0.5 * op.step_sd**2)
        )
        u = v * CYCLE_S
        reach = np.cumsum(u, axis=1)
        if reach[:, -1].min() >= distance_mm or width >= 2000:
            break
        width *= 2
    prev = reach - u
    u = np.where(reach <= distance_mm, u, np.maximum(distance_mm - prev, 0.0))
    used = prev < distance_mm
    return np.where(used, u, np.nan), np.where(used, v, np.nan)


def stroke_errors(
    distance_mm: float, op: Operator, effects: list, sigma_mm: float, n: int, seed: int
) -> np.ndarray:
    """Master − slave at the end of `n` simulated strokes (positive: the slave falls short)."""
    rng = np.random.default_rng(seed)
    u, v = hand_trials(distance_mm, op, n, rng)
    ok = ~np.isnan(u)
    d = np.zeros_like(u)
    d[ok] = per_step(u[ok], v[ok], effects) + sigma_mm * rng.standard_normal(int(ok.sum()))
    return distance_mm - d.sum(axis=1)


def model_moments(
    theta: np.ndarray, t1: Table1, n: int = 600, seed: int = 11
) -> tuple[np.ndarray, np.ndarray]:
    a, v30, beta, trial_sd = theta
    op = Operator(v30, beta, trial_sd)
    effs = _effects(a)
    errs = [
        stroke_errors(float(dm), op, effs, SIGMA_MM, n, seed + i)
        for i, dm in enumerate(t1.distance_mm)
    ]
    return np.array([e.mean() for e in errs]), np.array([e.std(ddof=1) for e in errs])


def table1_nll(mean: np.ndarray, std: np.ndarray, t1: Table1) -> np.ndarray:
    """−log-likelihood of each row's 5-trial mean and sd under a model's per-trial mean/sd.

    The sample mean of 5 trials ~ N(mean, std²/5); 4·s²/std² ~ χ²₄. Per distance."""
    std = np.maximum(std, 1e-9)
    nll_mean = -stats.norm.logpdf(t1.mean_mm, mean, std / math.sqrt(TRIALS))
    k = TRIALS - 1
    x = k * t1.std_mm**2 / std**2
    nll_sd = -(stats.chi2.logpdf(x, k) + np.log(2.0 * k * t1.std_mm / std**2))
    return nll_mean + nll_sd


BOUNDS = np.array([[0.0, 0.9], [5.0, 120.0], [0.0, 1.5], [0.0, 1.2]])


def calibrate(t1: Table1, start: np.ndarray | None = None, maxiter: int = 400) -> np.ndarray:
    """θ = (a, v30_mm_s, beta, trial_sd) minimising the Table 1 NLL (simulated moments)."""

    def f(z: np.ndarray) -> float:
        th = np.clip(z, BOUNDS[:, 0], BOUNDS[:, 1])
        pen = float(np.sum((z - th) ** 2)) * 1e3
        m, s = model_moments(th, t1)
        return float(table1_nll(m, s, t1).sum()) + pen

    starts = (
        [start]
        if start is not None
        else [np.array([a, v, 0.4, 0.4]) for a in (0.2, 0.5) for v in (25.0, 45.0)]
    )
    best = min(starts, key=f)
    res = minimize(
        f, best, method="Nelder-Mead", options={"xatol": 1e-3, "fatol": 1e-3, "maxiter": maxiter}
    )
    return np.clip(res.x, BOUNDS[:, 0], BOUNDS[:, 1])


def gaussian_fit(t1: Table1, step_mm: float = 5.0) -> float:
    """σ of the paper's Eq. 5 model best matching Table 1 (its only parameter), for the
    paper's own 5 mm in-silico step: mean 0, sd σ·√(D/step)."""

    def f(ls: np.ndarray) -> float:
        s = math.exp(float(ls[0])) * np.sqrt(t1.distance_mm / step_mm)
        return float(table1_nll(np.zeros_like(s), s, t1).sum())

    return math.exp(float(minimize(f, np.array([0.0]), method="Nelder-Mead").x[0]))


def gaussian_moments(
    sigma: float, t1: Table1, step_mm: float = 5.0
) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros_like(t1.distance_mm), sigma * np.sqrt(t1.distance_mm / step_mm)


def uniform_step_errors(
    effects: list,
    sigma_mm: float,
    steps_mm: tuple[float, ...] = (1, 2, 3, 4, 5, 10),
    stroke_mm: float = 120.0,
) -> dict[str, dict[str, float]]:
    """The paper's uniform-step experiment (Fig. 7): shortfall per step and over the stroke,
    each step taken in one cycle (speed = step / T)."""
    out = {}
    rng = np.random.default_rng(5)
    for s in steps_mm:
        n = int(stroke_mm // s)
        u = np.full(n, float(s))
        v = u / CYCLE_S
        d = per_step(u, v, effects) + sigma_mm * rng.standard_normal(n)
        out[f"{s:g}"] = {
            "speed_mm_s": float(s / CYCLE_S),
            "shortfall_per_step_mm": float(np.mean(u - d)),
            "stroke_error_mm": float(np.sum(u - d)),
        }
    return out


def training_error_ratio(effects: list, sigma_mm: float, n: int = 1500) -> float:
    """MAE/RMSE of the per-step error pooled over the paper's training data design (steps
    1–5 mm, 1500 each, section 4.1), taken at the operator's jittered speeds."""
    rng = np.random.default_rng(6)
    errs = []
    for s in (1.0, 2.0, 3.0, 4.0, 5.0):
        u = np.full(n, s)
        v = s / CYCLE_S * np.exp(0.3 * rng.standard_normal(n) - 0.045)
        d = per_step(u, v, effects) + sigma_mm * rng.standard_normal(n)
        errs.append(u - d)
    e = np.concatenate(errs)
    return float(np.mean(np.abs(e)) / np.sqrt(np.mean(e**2)))


class PaperOut(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    source: str
    what_eq5_gets_wrong: list[dict[str, Any]]
    cause: str
    effects: list[dict[str, Any]]
    operator: dict[str, float]
    table1: list[dict[str, float]]
    gain: dict[str, float]
    heldout_distance: list[dict[str, float]]
    uniform_steps: dict[str, dict[str, float]]
    table2_ratio: dict[str, float]
    plant_file: str | None


def paper_calibration(progress: Any = None) -> tuple[PaperOut, PlantSpec]:
    m = load_measurements()
    t1 = Table1.of(m)
    tick = progress or (lambda _msg: None)

    # 1. what the Gaussian in-silico model gets wrong
    sig = gaussian_fit(t1)
    gm, gs = gaussian_moments(sig, t1)
    frac = t1.mean_mm / t1.distance_mm
    z_mean = t1.mean_mm / (t1.std_mm / math.sqrt(TRIALS))
    slope = float(np.polyfit(np.log(t1.distance_mm), np.log(t1.std_mm), 1)[0])
    t2 = {r[0]: r[1] / math.sqrt(r[2]) for r in m["table2_prediction_error"]["rows"]}
    wrong = [
        {
            "figure": "Table 1 mean error",
            "eq5_predicts": "0 mm at every distance",
            "measured": f"{100 * frac.min():.1f}–{100 * frac.max():.1f} % of the distance, "
            f"always positive (slave short); z = {z_mean.min():.1f}–{z_mean.max():.1f}"
            " against zero",
        },
        {
            "figure": "Table 1 spread",
            "eq5_predicts": "sd ∝ distance^0.5 (independent steps)",
            "measured": f"sd ∝ distance^{slope:.2f} (log-log fit)",
        },
        {
            "figure": "Table 2 MAE/√MSE",
            "eq5_predicts": f"{GAUSS_RATIO:.3f} (Gaussian)",
            "measured": ", ".join(f"{k} {v:.3f}" for k, v in t2.items()),
        },
        {
            "figure": "uniform steps (Fig. 7–8)",
            "eq5_predicts": "the same zero-mean error for every step size and speed",
            "measured": "≤3 mm tracks, 5 mm falls short, 10 mm largest gap; >30 mm/s noticeable, "
            "≤16 mm/s minimal",
        },
    ]

    # 2–3. calibrate the extended plant (with the operator model) to all of Table 1
    tick("calibrate")
    theta = calibrate(t1)
    em, es = model_moments(theta, t1)
    a = float(theta[0])
    effects = _effects(a)
    nll_g = table1_nll(gm, gs, t1)
    nll_e = table1_nll(em, es, t1)

    # 4. gain on held-out distances: calibrate both models without a row, predict it
    held = []
    for i in range(t1.distance_mm.size):
        tick(f"hold out {t1.distance_mm[i]:g} mm")
        keep = np.array([j for j in range(t1.distance_mm.size) if j != i])
        tr, te = t1.take(keep), t1.take(np.array([i]))
        th_i = calibrate(tr, theta, maxiter=200)
        mi, si = model_moments(th_i, te)
        sg_i = gaussian_fit(tr)
        gmi, gsi = gaussian_moments(sg_i, te)
        held.append(
            {
                "distance_mm": float(te.distance_mm[0]),
                "measured_mean_mm": float(te.mean_mm[0]),
                "measured_sd_mm": float(te.std_mm[0]),
                "extended_mean_mm": float(mi[0]),
                "extended_sd_mm": float(si[0]),
                "eq5_mean_mm": 0.0,
                "eq5_sd_mm": float(gsi[0]),
                "extended_nll": float(table1_nll(mi, si, te)[0]),
                "eq5_nll": float(table1_nll(gmi, gsi, te)[0]),
            }
        )
    h_e = np.array([h["extended_nll"] for h in held])
    h_g = np.array([h["eq5_nll"] for h in held])
    h_err_e = np.array([h["extended_mean_mm"] - h["measured_mean_mm"] for h in held])
    h_err_g = np.array([-h["measured_mean_mm"] for h in held])

    uni = uniform_step_errors(effects, SIGMA_MM)
    ratio_e = training_error_ratio(effects, SIGMA_MM)
    table1 = [
        {
            "distance_mm": float(d),
            "measured_mean_mm": float(mm),
            "measured_sd_mm": float(s),
            "eq5_mean_mm": float(a0),
            "eq5_sd_mm": float(b0),
            "extended_mean_mm": float(a1),
            "extended_sd_mm": float(b1),
        }
        for d, mm, s, a0, b0, a1, b1 in zip(
            t1.distance_mm, t1.mean_mm, t1.std_mm, gm, gs, em, es, strict=True
        )
    ]
    gain = {
        "table1_nll_eq5": float(nll_g.sum()),
        "table1_nll_extended": float(nll_e.sum()),
        "heldout_nll_eq5": float(h_g.sum()),
        "heldout_nll_extended": float(h_e.sum()),
        "heldout_nll_gain_nats": float(h_g.sum() - h_e.sum()),
        "heldout_mean_rmse_eq5_mm": float(np.sqrt(np.mean(h_err_g**2))),
        "heldout_mean_rmse_extended_mm": float(np.sqrt(np.mean(h_err_e**2))),
        "eq5_sigma_mm": float(sig),
    }
    cause = (
        "Lost motion that grows with the step above ~3 mm and with the speed above "
        "~16 mm/s (step saturation + velocity lag): one-sided (the slave is always short), "
        "so the error is a steady fraction of the distance; its size follows the operator's "
        "speed, which varies from trial to trial (spread ∝ distance, not √distance) and is "
        "higher over short strokes (the 30 mm row's larger fraction). Eq. 5's zero-mean "
        "noise independent of step and speed cannot produce any of these."
    )
    ops = {
        "cycle_s": CYCLE_S,
        "v30_mm_s": float(theta[1]),
        "beta": float(theta[2]),
        "trial_sd": float(theta[3]),
        "step_sd": Operator(0, 0, 0).step_sd,
    }
    plant = PlantSpec(
        sigma_mm=SIGMA_MM,
        effects=effects,
        description="reference robot: calibrated to the paper's measurements by "
        "`rcs analyze --paper` (docs/analysis.md)",
        provenance={
            "source": m["source"],
            "operator_model": ops,
            "fixed": {
                "knee_mm": KNEE_MM,
                "knee_mm_s": KNEE_MM_S,
                "sigma_mm": "actuator accuracy ±0.02 mm as 3 sigma",
                "split": "step_saturation.slope·T = velocity_lag.slope_s",
            },
            "fitted": {"slope": a},
        },
    )
    out = PaperOut(
        source=m["source"],
        what_eq5_gets_wrong=wrong,
        cause=cause,
        effects=[{"name": e.name, "params": e.params()} for e in effects],
        operator=ops,
        table1=table1,
        gain=gain,
        heldout_distance=held,
        uniform_steps=uni,
        table2_ratio={
            "gaussian": GAUSS_RATIO,
            **{f"paper_{k}": v for k, v in t2.items()},
            "extended_training_design": ratio_e,
        },
        plant_file=None,
    )
    return out, plant


def plot_paper(out: PaperOut, report: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    d = np.array([r["distance_mm"] for r in out.table1])
    for key, lab, col, off in (
        ("measured", "paper Table 1", "k", 0.0),
        ("eq5", "Eq. 5 (Gaussian)", "tab:red", 1.5),
        ("extended", "extended plant", "tab:blue", -1.5),
    ):
        mu = np.array([r[f"{key}_mean_mm"] for r in out.table1])
        sd = np.array([r[f"{key}_sd_mm"] for r in out.table1])
        a1.errorbar(d + off, mu, yerr=sd, fmt="o-", color=col, label=lab, capsize=3)
    a1.set_xlabel("distance (mm)")
    a1.set_ylabel("end position error master − slave (mm), mean ± sd")
    a1.legend(fontsize=8)
    a1.set_title("Operator hand motion (Table 1)")
    for s, v in out.uniform_steps.items():
        n = int(120 // float(s))
        k = np.arange(n + 1)
        a2.plot(
            k * float(s),
            k * float(s) - k * v["shortfall_per_step_mm"],
            label=f"{s} mm steps ({v['speed_mm_s']:.0f} mm/s)",
        )
    a2.plot([0, 120], [0, 120], "k:", lw=0.8, label="master")
    a2.set_xlabel("master position (mm)")
    a2.set_ylabel("slave position (mm)")
    a2.set_title("Uniform steps on the extended plant (cf. Fig. 7)")
    a2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(report / "paper.png", dpi=90)
    plt.close(fig)


def paper_markdown(out: PaperOut) -> str:
    g = out.gain
    lines = [
        "# rcs analyze --paper",
        "",
        f"Source: {out.source}",
        "",
        "## What the paper's in-silico model (Eq. 5) gets wrong",
        "",
        "| figure | Eq. 5 predicts | measured |",
        "|---|---|---|",
    ]
    lines += [
        f"| {w['figure']} | {w['eq5_predicts']} | {w['measured']} |"
        for w in out.what_eq5_gets_wrong
    ]
    lines += ["", "## Cause", "", out.cause, "", "## Calibrated reference robot", ""]
    lines += [
        f"- **{e['name']}**: " + ", ".join(f"`{k}` = {v:.4g}" for k, v in e["params"].items())
        for e in out.effects
    ]
    lines += [
        f"- noise sigma {SIGMA_MM:.4g} mm (actuator ±0.02 mm as 3σ)",
        "- operator model: " + ", ".join(f"{k} {v:.3g}" for k, v in out.operator.items()),
        "",
        "| distance mm | measured | Eq. 5 | extended |",
        "|---|---|---|---|",
    ]
    for r in out.table1:
        lines.append(
            f"| {r['distance_mm']:g} | {r['measured_mean_mm']:.2f} ± "
            f"{r['measured_sd_mm']:.2f} | {r['eq5_mean_mm']:.2f} ± {r['eq5_sd_mm']:.2f}"
            f" | {r['extended_mean_mm']:.2f} ± {r['extended_sd_mm']:.2f} |"
        )
    lines += [
        "",
        "## Gain (distances held out of the calibration, one at a time)",
        "",
        f"- NLL of the held-out rows: Eq. 5 {g['heldout_nll_eq5']:.1f}, extended "
        f"{g['heldout_nll_extended']:.1f} (gain {g['heldout_nll_gain_nats']:.1f} nats)",
        f"- RMS error of the predicted mean: Eq. 5 {g['heldout_mean_rmse_eq5_mm']:.2f} mm, "
        f"extended {g['heldout_mean_rmse_extended_mm']:.2f} mm",
        "",
        "| held-out distance | measured | Eq. 5 | extended |",
        "|---|---|---|---|",
    ]
    for h in out.heldout_distance:
        lines.append(
            f"| {h['distance_mm']:g} | {h['measured_mean_mm']:.2f} ± "
            f"{h['measured_sd_mm']:.2f} | 0 ± {h['eq5_sd_mm']:.2f} | "
            f"{h['extended_mean_mm']:.2f} ± {h['extended_sd_mm']:.2f} |"
        )
    lines += [
        "",
        "## Uniform steps (paper Fig. 7–8) on the extended plant",
        "",
        "| step mm | speed mm/s | shortfall per step mm | over 120 mm |",
        "|---|---|---|---|",
    ]
    for s, v in out.uniform_steps.items():
        lines.append(
            f"| {s} | {v['speed_mm_s']:.0f} | {v['shortfall_per_step_mm']:.4f} | "
            f"{v['stroke_error_mm']:.2f} |"
        )
    t = out.table2_ratio
    lines += [
        "",
        "## Table 2 shape: MAE/√MSE",
        "",
        ", ".join(f"{k} {v:.3f}" for k, v in t.items()),
        "",
        "A Gaussian error gives 0.80 whatever its σ; the paper's 0.27–0.29 says the error "
        "is concentrated in a minority of samples. The extended plant's pooled error over "
        "the training design is concentrated in the large/fast steps, which lowers the "
        "ratio, but not to 0.27: the rest is in how the paper's RNNs mispredict, which "
        "a plant model alone does not determine.",
        "",
        "![paper](paper.png)",
        "",
    ]
    return "\n".join(lines)


def run_paper(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    # no monitor thread beside the bar: the analysis forks its workers only from a
    # process without other threads (tools/analysis/parallel.py)
    tqdm.monitor_interval = 0

    bar = tqdm(desc="calibrate", unit="fit", disable=args.no_progress, leave=False)

    def progress(msg: str) -> None:
        bar.set_postfix_str(msg, refresh=False)
        bar.update(1)

    try:
        out, plant = paper_calibration(progress)
    finally:
        bar.close()
    report = Path(args.report) if args.report else None
    plant_out = (
        Path(args.plant_out)
        if args.plant_out
        else (report / "reference_robot.json" if report else None)
    )
    if plant_out:
        plant_out.parent.mkdir(parents=True, exist_ok=True)
        plant.dump(plant_out)
        out = out.model_copy(update={"plant_file": str(plant_out)})
    if args.json_out:
        Path(args.json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json_out).write_text(out.model_dump_json(indent=2) + "\n", encoding="utf-8")
    if report:
        report.mkdir(parents=True, exist_ok=True)
        if not args.no_plots:
            plot_paper(out, report)
        (report / "report.md").write_text(paper_markdown(out), encoding="utf-8")
    g = out.gain
    print("effects: " + ", ".join(f"{e['name']} {e['params']}" for e in out.effects))
    print(
        f"Table 1 held-out NLL: Eq. 5 {g['heldout_nll_eq5']:.1f} → extended "
        f"{g['heldout_nll_extended']:.1f}; mean error RMSE {g['heldout_mean_rmse_eq5_mm']:.2f}"
        f" → {g['heldout_mean_rmse_extended_mm']:.2f} mm"
    )
    return 0
