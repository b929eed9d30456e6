"""Fitting candidate models, blocked cross-validation by run, stepwise selection, bootstrap.

Selection is by held-out likelihood: every candidate effect is fitted on the training runs
of each fold and scored on the held-out runs, so a flexible effect that only fits noise
loses. An effect is added only while the best candidate's held-out gain is significant
(paired over runs), and a backward pass then drops any effect the others make redundant, so
the chosen set does not depend on the order candidates were tried in. Fold fits start from
the full-data optimum (cheap, and the held-out score is still computed with parameters fitted
without the held-out runs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from tools.analysis.data import StepData, run_folds
from tools.analysis.model import DataRanges, Model, start_grid

CANDIDATES = ("scale", "stiction", "step_saturation", "velocity_lag", "backlash", "periodic",
              "ar1")
Z_CRIT = 3.0  # paired z of the held-out gain over runs needed to add (or keep) an effect
MIN_GAIN_NATS = 4.0  # and at least this much total held-out log-likelihood
SCREEN_NATS = 2.0  # an effect that does not gain this much in-sample cannot gain held-out
# an effect this far behind the best candidate in-sample (nats, or fraction of the best's gain)
# cannot overtake it held out: it is reported as screened and not cross-validated
SCREEN_BEHIND_NATS = 25.0
SCREEN_BEHIND_FRAC = 0.02

Progress = Callable[[str], None]


@dataclass
class Fit:
    model: Model
    x: np.ndarray
    nll: float


@dataclass
class CVScore:
    """Held-out NLL per run (global run index) and the fold fits that produced it."""

    run_nll: np.ndarray
    run_steps: np.ndarray
    fold_x: list[np.ndarray]


@dataclass
class Candidate:
    name: str
    fit: Fit
    cv: CVScore | None
    gain_nats: float  # total held-out log-likelihood gain over the current model
    z: float
    insample_gain_nats: float

    def summary(self) -> dict[str, float | str | None]:
        scored = self.cv is not None
        return {"effect": self.name, "insample_gain_nats": round(self.insample_gain_nats, 3),
                "heldout_gain_nats": round(self.gain_nats, 3) if scored else None,
                "z": round(self.z, 2) if scored else None,
                "cross_validated": scored}


@dataclass
class Selection:
    final: Fit
    final_cv: CVScore
    baseline_cv: CVScore  # the starting model (no effects or --baseline effects), t noise
    trace: list[dict] = field(default_factory=list)


def optimise(model: Model, data: StepData, starts: list[np.ndarray], maxiter: int = 200,
             tol_nats: float = 1e-4) -> Fit:
    """Minimise the NLL from each start with bounded L-BFGS-B; keep the best.

    `tol_nats` is the absolute change of the total NLL that counts as converged (L-BFGS-B's
    own tolerance is relative, which on a large log means far more precision than needed)."""
    sc = model.scales
    best: Fit | None = None

    def f(xs: np.ndarray) -> float:
        v = model.nll(xs * sc, data)
        return v if np.isfinite(v) else 1e300

    for x0 in starts:
        x0 = model.clip(np.asarray(x0, dtype=float))
        ftol = tol_nats / max(abs(model.nll(x0, data)), 1.0)
        res = minimize(f, x0 / sc, method="L-BFGS-B", bounds=model.bounds,
                       options={"maxiter": maxiter, "eps": 1e-6, "ftol": ftol})
        x = model.clip(res.x * sc)
        val = model.nll(x, data)
        if best is None or val < best.nll:
            best = Fit(model, x, val)
    assert best is not None
    return best


def noise_start(resid: np.ndarray, moving: np.ndarray) -> dict[str, float]:
    r = resid[moving]
    mad = float(np.median(np.abs(r - np.median(r)))) * 1.4826 if r.size else 1e-3
    return {"log_sigma": float(np.log(max(mad, 1e-6))), "log_df": float(np.log(10.0))}


def fit_new(model: Model, data: StepData, current: Fit | None, new: str | None,
            n_best: int = 1) -> Fit:
    """Fit `model` = current effects + `new`, starting from the current fit and a grid."""
    params: dict[str, dict[str, float]] = current.model.split(current.x) if current else {}
    if current is not None:
        resid = current.model.innovations(current.x, data)
    else:
        resid = data.d_mm - data.u_mm
    params.setdefault("noise", noise_start(resid, data.moving))
    grid = [dict(g) for g in start_grid(new, data, model.ranges, resid)] if new else [{}]
    starts = []
    for g in grid:
        p = {k: dict(v) for k, v in params.items()}
        if new:
            p[new] = g
        starts.append(model.clip(model.join(p)))
    if len(starts) > n_best:
        vals = [model.nll(s, data) for s in starts]
        starts = [starts[i] for i in np.argsort(vals)[:n_best]]
    return optimise(model, data, starts, tol_nats=1e-3)


def cross_validate(fit: Fit, data: StepData, folds: list[np.ndarray],
                   fold_data: list[tuple[StepData, StepData]], maxiter: int = 60) -> CVScore:
    run_nll = np.zeros(data.n_runs)
    run_steps = np.bincount(data.layout.run_of, weights=data.moving, minlength=data.n_runs)
    fold_x = []
    for test_runs, (train, test) in zip(folds, fold_data, strict=True):
        fx = optimise(fit.model, train, [fit.x], maxiter=maxiter, tol_nats=1e-2).x
        fold_x.append(fx)
        per = np.bincount(test.layout.run_of, weights=fit.model.step_nll(fx, test),
                          minlength=test.n_runs)
        run_nll[test_runs] = per
    return CVScore(run_nll, run_steps, fold_x)


def paired_gain(base: CVScore, new: CVScore) -> tuple[float, float]:
    """Total held-out gain (nats) and its paired z over runs."""
    g = base.run_nll - new.run_nll
    total = float(g.sum())
    sd = float(g.std(ddof=1)) if g.size > 1 else 0.0
    if sd <= 1e-12:
        return total, 0.0
    return total, float(g.mean() / (sd / np.sqrt(g.size)))


def significant(gain: float, z: float) -> bool:
    return gain > MIN_GAIN_NATS and z > Z_CRIT


def select(data: StepData, start_effects: tuple[str, ...] = (), *, k_folds: int = 5,
           seed: int = 0, progress: Progress | None = None) -> Selection:
    """Stepwise (forward, then backward) selection of effects by held-out likelihood."""
    ranges = DataRanges.of(data)
    folds = run_folds(data.n_runs, k_folds, seed)
    all_runs = np.arange(data.n_runs)
    fold_data = [(data.subset(np.setdiff1d(all_runs, f)), data.subset(f)) for f in folds]
    tick = progress or (lambda _msg: None)

    current = fit_new(Model.of(start_effects, ranges), data, None, None)
    for name in start_effects:  # refine the given baseline's effects from their own grids
        others = tuple(n for n in start_effects if n != name)
        sub = fit_new(Model.of(others, ranges), data, None, None)
        cand = fit_new(current.model, data, sub, name)
        if cand.nll < current.nll:
            current = cand
    cur_cv = cross_validate(current, data, folds, fold_data)
    base_cv = cur_cv
    trace: list[dict] = []

    def fit_candidate(names: tuple[str, ...], name: str, ref: Fit) -> Candidate:
        tick(f"fit {'+'.join(names) or 'none'}")
        model = Model.of(names, ranges)
        if name in names:  # adding `name`
            fit = fit_new(model, data, ref, name)
        else:  # removing `name`: refit the smaller model from the larger one
            fit = optimise(model, data, [model.join(ref.model.split(ref.x))])
        ins = ref.nll - fit.nll
        return Candidate(name, fit, None, ins, 0.0, ins)

    def score(c: Candidate, ref_cv: CVScore) -> None:
        tick(f"cv {'+'.join(c.fit.model.names) or 'none'}")
        c.cv = cross_validate(c.fit, data, folds, fold_data)
        c.gain_nats, c.z = paired_gain(ref_cv, c.cv)

    while True:
        cands = [fit_candidate((*current.model.names, n), n, current)
                 for n in CANDIDATES if n not in current.model.names]
        top = max((c.insample_gain_nats for c in cands), default=0.0)
        for c in cands:
            behind = top - c.insample_gain_nats
            if c.insample_gain_nats >= SCREEN_NATS and not (
                    behind > SCREEN_BEHIND_NATS and behind > SCREEN_BEHIND_FRAC * top):
                score(c, cur_cv)
        sig = [c for c in cands if c.cv is not None and significant(c.gain_nats, c.z)]
        trace.append({"step": "forward", "from": list(current.model.names),
                      "candidates": [c.summary() for c in cands]})
        if not sig:
            break
        best = max(sig, key=lambda c: c.gain_nats)
        # an equally good simpler effect (not significantly worse than the best) wins
        for c in sorted(sig, key=lambda c: c.fit.model.n_effect_params):
            assert c.cv is not None and best.cv is not None
            _g, z = paired_gain(c.cv, best.cv)
            if c.fit.model.n_effect_params < best.fit.model.n_effect_params and z < 1.0:
                best = c
                break
        assert best.cv is not None
        trace[-1]["added"] = best.name
        current, cur_cv = best.fit, best.cv

    changed = True
    while changed and len(current.model.names) > 1:
        changed = False
        for n in current.model.names:
            if n in start_effects:
                continue
            rest = tuple(m for m in current.model.names if m != n)
            c = fit_candidate(rest, n, current)
            score(c, cur_cv)
            assert c.cv is not None
            keep, z = paired_gain(c.cv, cur_cv)  # what keeping `n` gains over dropping it
            trace.append({"step": "backward", "effect": n, "keep_gain_nats": round(keep, 3),
                          "z": round(z, 2)})
            if not significant(keep, z):
                trace[-1]["dropped"] = True
                current, cur_cv, changed = c.fit, c.cv, True
                break
    return Selection(current, cur_cv, base_cv, trace)


def bootstrap(fit: Fit, data: StepData, n_boot: int, seed: int,
              progress: Progress | None = None) -> np.ndarray:
    """Parameter replicates from refits on runs resampled with replacement."""
    rng = np.random.default_rng(seed + 7919)
    out = np.empty((n_boot, fit.x.size))
    for b in range(n_boot):
        if progress:
            progress("bootstrap")
        runs = rng.integers(0, data.n_runs, data.n_runs)
        out[b] = optimise(fit.model, data.subset(runs), [fit.x], maxiter=60, tol_nats=1e-2).x
    return out
