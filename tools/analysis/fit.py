"""Fitting candidate models, blocked cross-validation, stepwise selection, bootstrap.

Selection is by held-out likelihood: every candidate effect is fitted on the training units
(runs, or blocks of steps within runs for short logs) of each fold and scored on the held-out
ones, so a flexible effect that only fits noise loses. An effect is added only while the best
candidate's held-out gain is significant (paired over units) *and* it is a confident cause:
its estimate is not at a bound of its search range and it does not need noise many times the
residual spread of some bin. A backward pass then drops any effect the others make redundant,
or whose presence makes a held-out gain metric worse than the model without it (open-loop
end-of-run error, distribution distance; likelihood is the selection itself). A rejected
candidate is recorded with its reason. Fold fits start from the full-data optimum (cheap; the
held-out score still uses parameters fitted without the held-out units).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import stats
from scipy.optimize import minimize

from firmware_shims.world.plant import (
    EFFECT_TYPES,
    LIBRARY_NAMES,
    NOISE_EFFECTS,
    PlantSpec,
    baseline_plant,
    deterministic_response,
    simulate_runs,
)
from tools.analysis.data import StepData, Units
from tools.analysis.model import DataRanges, Model, neutral, start_grid
from tools.analysis.parallel import pmap

#: the library's effects, in the order the plant defines them (its candidate order)
CANDIDATES = LIBRARY_NAMES
Z_CRIT = 3.0  # paired z of the held-out gain over units needed to add (or keep) an effect
# ar1 while the Ljung–Box test flags the model without it (at the family-wise level: that test
# is the evidence of autocorrelation, the held-out gain shows the coefficient carries over)
Z_CRIT_FLAGGED_AR1 = 2.0
MIN_GAIN_NATS = 4.0  # and at least this much total held-out log-likelihood
SCREEN_NATS = 2.0  # an effect that does not gain this much in-sample cannot gain held-out
# an effect this far behind the best candidate in-sample (nats, or fraction of the best's gain)
# cannot overtake it held out: it is reported as screened and not cross-validated
SCREEN_BEHIND_NATS = 25.0
SCREEN_BEHIND_FRAC = 0.02
QUICK_ITER = 30  # L-BFGS-B iterations of the screening fit of each candidate
WORSE_Z = 2.0  # a held-out metric is worse when its paired increase has z above this ...
WORSE_FRAC = 0.05  # ... and it grows by more than this fraction
NOISE_RATIO = 3.0  # model noise scale / baseline robust residual spread in a bin: not explained
# a grid move gaining less only trades which positions sit next to a threshold: it is not a
# better grid (a fold fit that takes it rounds held-out positions the wrong way)
GRID_MOVE_NATS = 0.5
SIM_REPEATS = 16  # simulations per held-out fold for the distribution distance
PARTNERS = 3  # strongest other candidates a rejected one is refitted with
BOOT_MAXITER = 200  # L-BFGS-B iterations of a bootstrap refit ...
BOOT_TOL_NATS = 1e-3  # ... converged to this change of the (weighted) NLL
NEWTON_STEPS = 8  # Newton steps of a bootstrap refit before it is left to L-BFGS-B
NEWTON_EPS = 1e-6  # finite-difference step (scaled units, as L-BFGS-B's)
NEWTON_RCOND = 1e-10  # curvature directions this much flatter than the steepest stay put
NEWTON_MIN_SHRINK = 1.0 / 64.0  # a step halved this far without gain: not converging
TIE_Z = 1.0  # candidates whose held-out gains differ by less (paired z) are indistinguishable
STAND_IN_SHARE = 0.5  # after a rejection, a candidate must gain this share of what it gained

Progress = Callable[[str], None]


@dataclass
class Fit:
    model: Model
    x: np.ndarray
    nll: float


@dataclass
class CVScore:
    """Held-out NLL per unit and the fold fits that produced it."""

    unit_nll: np.ndarray
    fold_x: list[np.ndarray]


@dataclass
class Candidate:
    name: str
    fit: Fit
    cv: CVScore | None
    gain_nats: float  # total held-out log-likelihood gain over the current model
    z: float
    insample_gain_nats: float
    rejected: str = ""  # why a significant candidate was not accepted as a cause

    def summary(self) -> dict[str, float | str | None]:
        scored = self.cv is not None
        out: dict[str, float | str | None] = {
            "effect": self.name,
            "insample_gain_nats": round(self.insample_gain_nats, 3),
            "heldout_gain_nats": round(self.gain_nats, 3) if scored else None,
            "z": round(self.z, 2) if scored else None,
            "cross_validated": scored,
        }
        if self.rejected:
            out["rejected"] = self.rejected
        return out


@dataclass
class Rejection:
    """A library effect that explained held-out likelihood but was not accepted as a cause."""

    effect: str
    params: dict[str, float]
    reason: str
    gain_nats: float
    z: float


@dataclass
class Selection:
    final: Fit
    final_cv: CVScore
    baseline_cv: CVScore  # the starting model (no effects or --baseline effects), t noise
    units: Units
    folds: list[np.ndarray]
    trace: list[dict] = field(default_factory=list)
    rejections: list[Rejection] = field(default_factory=list)
    closest: Candidate | None = None  # best not-accepted candidate of the last forward round
    ties: list[dict] = field(default_factory=list)  # tied sets (Indistinguishable fields)


def excitation_hint(data: StepData, names: list[str]) -> str:
    """What a log would need to tell these effects apart (what its excitation lacks)."""
    m = data.moving
    au, av = np.abs(data.u_mm[m]), np.abs(data.v_mm_s[m])
    lacks = []
    if np.unique(np.round(au, 2)).size < 4 or float(np.std(au)) < 0.05 * float(np.mean(au)):
        lacks.append("several step sizes")
    if np.unique(np.round(av, 1)).size < 4 or float(np.std(av)) < 0.05 * float(np.mean(av)):
        lacks.append("several speeds, independent of the step size")
    elif abs(float(np.corrcoef(au, av)[0, 1])) > 0.9:
        lacks.append("speeds that vary independently of the step size")
    if int(data.reversal.sum()) < 10:
        lacks.append("reversals")
    need = " and ".join(lacks) if lacks else "more runs (the held-out gains are within noise)"
    return f"record {need} to separate {', '.join(names)}"


def _grid_refine(model: Model, data: StepData, w: np.ndarray | None, x: np.ndarray) -> np.ndarray:
    """Coordinate search over the step grid's pitch and phase (the likelihood is piecewise
    constant in them: gradients are zero almost everywhere). A pitch change keeps the grid
    point nearest the log's centre in place, so pitch and phase do not fight. Scans across
    the pitch find the grid; a local search with halving steps then places it to 1/4096 of a
    pitch (a grid off by a few thousandths of its pitch rounds the positions nearest its
    thresholds the wrong way: whole-pitch errors that look like heavy tails)."""
    i_q, i_p = model.index("quantisation", "step_mm"), model.index("quantisation", "phase_mm")
    r = model.ranges
    centre = 0.5 * (r.x_lo + r.x_hi)
    best, best_v = x.copy(), model.nll(x, data, w)

    def pitch_trial(q: float, ph: float, rel: float, at: float = centre) -> tuple[float, float]:
        """Pitch changed by `rel`, the grid point nearest `at` held in place."""
        qq = q * (1.0 + rel)
        return qq, at - (at - ph) / q * qq

    def keep_better(trials: list[tuple[float, float]]) -> bool:
        nonlocal best, best_v
        better = False
        for qq, pp in trials:
            y = best.copy()
            y[i_q], y[i_p] = qq, pp
            y = model.clip(y)
            f = model.nll(y, data, w)
            if f < best_v - GRID_MOVE_NATS:
                best, best_v, better = y, f, True
        return better

    for fine in (1.0, 0.25):
        for which in ("q", "p", "q"):
            q, ph = best[i_q], best[i_p]
            if which == "q":
                step = fine * 0.25 * q / r.x_span
                keep_better([pitch_trial(q, ph, step * k) for k in range(-4, 5)])
            else:
                keep_better(
                    [(q, ph + q * f * fine) for f in np.linspace(-0.5, 0.5, 12, endpoint=False)]
                )
    # locally, each end of the span moves alone too (a pitch change about either end)
    ph_frac = 1.0 / 96.0
    for _ in range(60):
        if ph_frac < 1.0 / 4096.0:
            break
        q, ph = best[i_q], best[i_p]
        q_rel = 2.0 * ph_frac * q / r.x_span  # moves the far end by ph_frac of a pitch
        local = [(q, ph - q * ph_frac), (q, ph + q * ph_frac)]
        for at in (centre, r.x_lo, r.x_hi):
            local += [pitch_trial(q, ph, -q_rel, at), pitch_trial(q, ph, q_rel, at)]
        if not keep_better(local):
            ph_frac *= 0.5
    return best


def optimise(
    model: Model,
    data: StepData,
    starts: list[np.ndarray],
    w: np.ndarray | None = None,
    maxiter: int = 200,
    tol_nats: float = 1e-4,
    refine_grid: bool = True,
) -> Fit:
    """Minimise the (weighted) NLL from each start with bounded L-BFGS-B; keep the best.

    `tol_nats` is the absolute change of the total NLL that counts as converged (L-BFGS-B's
    own tolerance is relative, which on a large log means far more precision than needed).
    Piecewise-constant parameters (a step grid's pitch and phase) are searched on a grid
    and held fixed in L-BFGS-B (left out of the search, so they cost no gradient terms)."""
    sc = model.scales
    best: Fit | None = None
    free = ~model.piecewise
    bounds = list(zip(model.lo[free] / sc[free], model.hi[free] / sc[free], strict=True))
    for x0 in starts:
        x0 = model.clip(np.asarray(x0, dtype=float))
        if "quantisation" in model.names and refine_grid:
            x0 = _grid_refine(model, data, w, x0)
        if not free.any():
            val = model.nll(x0, data, w)
            if best is None or val < best.nll:
                best = Fit(model, x0, val)
            continue
        base = x0.copy()

        def full(xs: np.ndarray, base: np.ndarray = base) -> np.ndarray:
            x = base.copy()
            x[free] = xs * sc[free]
            return x

        def f(xs: np.ndarray) -> float:
            v = model.nll(full(xs), data, w)
            return v if np.isfinite(v) else 1e300

        ftol = tol_nats / max(abs(model.nll(x0, data, w)), 1.0)
        res = minimize(
            f,
            x0[free] / sc[free],
            method="L-BFGS-B",
            bounds=bounds,
            options={"maxiter": maxiter, "eps": 1e-6, "ftol": ftol},
        )
        x = model.clip(full(res.x))
        val = model.nll(x, data, w)
        if best is None or val < best.nll:
            best = Fit(model, x, val)
    assert best is not None
    return best


def noise_start(resid: np.ndarray, moving: np.ndarray) -> dict[str, float]:
    r = resid[moving]
    mad = float(np.median(np.abs(r - np.median(r)))) * 1.4826 if r.size else 1e-3
    return {"log_sigma": float(np.log(max(mad, 1e-6))), "log_df": float(np.log(10.0))}


def fit_new(
    model: Model,
    data: StepData,
    current: Fit | None,
    new: str | None,
    n_best: int = 1,
    maxiter: int = 200,
    given: dict[str, dict[str, float]] | None = None,
) -> Fit:
    """Fit `model` = current effects + `new`, starting from the current fit and a grid; an
    effect of the model in neither starts from `given` (a baseline plant's values), else
    from its neutral parameters."""
    params: dict[str, dict[str, float]] = current.model.split(current.x) if current else {}
    for n in model.names:
        if n != new and n not in params:
            params[n] = dict(given[n]) if given and n in given else neutral(n, data, model.ranges)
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
    if new:
        n_best = max(n_best, EFFECT_TYPES[new].basins)
    if len(starts) > n_best:
        vals = [model.nll(s, data) for s in starts]
        starts = [starts[i] for i in np.argsort(vals)[:n_best]]
    return optimise(model, data, starts, maxiter=maxiter, tol_nats=1e-3)


def cross_validate(
    fit: Fit, data: StepData, units: Units, folds: list[np.ndarray], maxiter: int = 60
) -> CVScore:
    unit_nll = np.zeros(units.n_units)

    def fold_fit(test: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w_test = units.weights(test)
        fx = optimise(
            fit.model, data, [fit.x], 1.0 - w_test, maxiter=maxiter, tol_nats=1e-2, refine_grid=True
        ).x
        return fx, fit.model.terms(fx, data).unit_nll(data, w_test, units.unit_of, units.n_units)

    fold_x = []
    for test, (fx, per) in zip(folds, pmap(fold_fit, folds), strict=True):
        fold_x.append(fx)
        unit_nll[test] = per[test]
    return CVScore(unit_nll, fold_x)


def paired_gain(base: CVScore, new: CVScore) -> tuple[float, float]:
    """Total held-out gain (nats) and its paired z over units."""
    g = base.unit_nll - new.unit_nll
    total = float(g.sum())
    sd = float(g.std(ddof=1)) if g.size > 1 else 0.0
    if sd <= 1e-12:
        return total, 0.0
    return total, float(g.mean() / (sd / np.sqrt(g.size)))


def significant(gain: float, z: float, z_crit: float = Z_CRIT) -> bool:
    return gain > MIN_GAIN_NATS and z > z_crit


def _innovations(fit: Fit, data: StepData) -> tuple[np.ndarray, np.ndarray | None]:
    """The fit's innovations and, when the model has a spread, its noise scale per step."""
    t = fit.model.terms(fit.x, data)
    return t.eta0, (t.sigma if "spread" in fit.model.names else None)


def autocorrelated(fit: Fit, data: StepData) -> bool:
    """Whether the Ljung–Box test flags the fit's innovations at the family-wise level (the
    diagnostics' own test, on standardised innovations when the model has a spread)."""
    from tools.analysis.diagnostics import autocorrelation_flagged

    eta, scale = _innovations(fit, data)
    return autocorrelation_flagged(eta, data, int("ar1" in fit.model.names), scale)


def periodic_seen(fit: Fit, data: StepData) -> bool:
    """Whether the periodicity test (whole cycles) flags the fit's innovations at the
    family-wise level."""
    from tools.analysis.diagnostics import periodicity_flagged

    eta, scale = _innovations(fit, data)
    return periodicity_flagged(eta, data, scale)


@dataclass
class HeldOutPaths:
    """Held-out open-loop end errors per unit and simulated vs measured per-step errors."""

    end_err: np.ndarray  # per unit: measured minus predicted displacement over the unit
    sim_err: np.ndarray
    meas_err: np.ndarray


def heldout_paths(
    plants: list[PlantSpec],
    data: StepData,
    units: Units,
    folds: list[np.ndarray],
    seed: int = 12345,
) -> HeldOutPaths:
    """Open-loop and simulated behaviour of each fold's plant on its held-out units; the
    simulation uses the same random numbers for every model (a paired comparison)."""
    rng = np.random.default_rng(seed)
    seeds = [[rng.integers(1 << 31) for _ in range(SIM_REPEATS)] for _ in folds]

    def fold_paths(k: int) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        test, plant = folds[k], plants[k]
        sel = units.weights(test) > 0
        det = deterministic_response(
            data.u_mm, data.v_mm_s, data.start_mm, plant.effects, data.layout, data.carried
        )
        per_unit = np.bincount(units.unit_of, weights=data.d_mm - det, minlength=units.n_units)
        m = sel & data.moving
        sims = []
        for s in seeds[k]:
            d_sim = simulate_runs(
                plant,
                data.u_mm,
                data.v_mm_s,
                data.start_mm,
                data.layout,
                np.random.default_rng(s),
                data.carried,
            )
            sims.append((d_sim - data.u_mm)[m])
        return per_unit[test], sims, (data.d_mm - data.u_mm)[m]

    end = np.zeros(units.n_units)
    sims, meas = [], []
    for test, (end_k, sims_k, meas_k) in zip(
        folds, pmap(fold_paths, range(len(folds))), strict=True
    ):
        end[test] = end_k
        sims += sims_k
        meas.append(meas_k)
    return HeldOutPaths(end, np.concatenate(sims), np.concatenate(meas))


def baseline_plants(
    data: StepData, units: Units, folds: list[np.ndarray], baseline: PlantSpec | None
) -> list[PlantSpec]:
    """The reference the report's gains are measured against, per fold: the given baseline
    plant, or the paper's Eq. 5 with sigma the training steps' RMS error."""
    if baseline is not None:
        return [baseline] * len(folds)
    out = []
    for f in folds:
        train = (units.weights(f) == 0) & data.moving
        r = (data.d_mm - data.u_mm)[train]
        out.append(baseline_plant(float(np.sqrt(np.mean(r**2)))))
    return out


def worse_metrics(
    ref: HeldOutPaths, new: HeldOutPaths, sigma_mm: float, check_w1: bool = True
) -> list[str]:
    """Held-out gain metrics the new model makes worse (beyond their noise: paired over units
    for the end error; for W1, 5 % or σ/(2√n) — about 2 standard errors of the difference —
    simulated `SIM_REPEATS` times against the same measured steps)."""
    out = []
    e0, e1 = ref.end_err**2, new.end_err**2
    diff = e1 - e0
    rms0, rms1 = np.sqrt(e0.mean()), np.sqrt(e1.mean())
    sd = float(diff.std(ddof=1)) if diff.size > 1 else 0.0
    z = float(diff.mean() / (sd / np.sqrt(diff.size))) if sd > 0 else 0.0
    if rms1 > rms0 * (1.0 + WORSE_FRAC) and z > WORSE_Z:
        out.append(
            f"held-out open-loop end-of-run error worse with it ({rms0:.3g} → {rms1:.3g} mm RMS)"
        )
    w0 = stats.wasserstein_distance(ref.meas_err, ref.sim_err)
    w1 = stats.wasserstein_distance(new.meas_err, new.sim_err)
    tol = max(WORSE_FRAC * w0, 0.5 * sigma_mm / np.sqrt(max(new.meas_err.size, 1)))
    if check_w1 and w1 > w0 + tol:
        out.append(f"held-out distribution distance W1 worse with it ({w0:.3g} → {w1:.3g} mm)")
    return out


def noise_inconsistent(
    model: Model, x: np.ndarray, data: StepData, base_resid: np.ndarray
) -> list[str]:
    """Bins (of step size, speed, position, direction) where the model's noise scale exceeds
    NOISE_RATIO times the baseline residual's robust spread: the model has not explained them
    (it needs noise the data there does not have)."""
    from tools.analysis.diagnostics import bin_labels

    sig = model.terms(x, data).sigma
    m = data.moving
    out = []
    for var, values, cat in (
        ("step_mm", np.abs(data.u_mm), False),
        ("speed_mm_s", np.abs(data.v_mm_s), False),
        ("position_mm", data.x_before_mm, False),
        ("direction", np.sign(data.u_mm), True),
    ):
        lab = bin_labels(values[m], categorical=cat)
        r, s = base_resid[m], sig[m]
        for k in np.unique(lab):
            sel = lab == k
            if sel.sum() < 20:
                continue
            rb = r[sel]
            spread = 1.4826 * float(np.median(np.abs(rb - np.median(rb))))
            if float(np.mean(s[sel])) > NOISE_RATIO * max(spread, 1e-9):
                out.append(var)
                break
    return out


def select(
    data: StepData,
    start_effects: tuple[str, ...] = (),
    *,
    k_folds: int = 5,
    seed: int = 0,
    progress: Progress | None = None,
    candidates: tuple[str, ...] = CANDIDATES,
    baseline: PlantSpec | None = None,
) -> Selection:
    """Stepwise (forward, then backward) selection of effects by held-out likelihood."""
    ranges = DataRanges.of(data)
    units = Units.of(data)
    folds = units.folds(k_folds, seed)
    tick = progress or (lambda _msg: None)
    base_resid = data.d_mm - data.u_mm

    given = {e.name: e.params() for e in baseline.effects} if baseline else None
    current = fit_new(Model.of(start_effects, ranges), data, None, None, given=given)
    for name in start_effects:  # refine the given baseline's effects from their own grids
        others = tuple(n for n in start_effects if n != name)
        sub = fit_new(Model.of(others, ranges), data, None, None, given=given)
        cand = fit_new(current.model, data, sub, name)
        if cand.nll < current.nll:
            current = cand
    cur_cv = cross_validate(current, data, units, folds)
    base_cv = cur_cv
    trace: list[dict] = []
    rejections: list[Rejection] = []
    closest: Candidate | None = None
    ties: list[dict] = []

    def fit_candidate(names: tuple[str, ...], name: str, ref: Fit, maxiter: int = 200) -> Candidate:
        tick(f"fit {'+'.join(names) or 'none'}")
        model = Model.of(names, ranges)
        if name in names:  # adding `name`
            fit = fit_new(model, data, ref, name, maxiter=maxiter)
        else:  # removing `name`: refit the smaller model from the larger one
            fit = optimise(model, data, [model.join(ref.model.split(ref.x))])
        ins = ref.nll - fit.nll
        return Candidate(name, fit, None, ins, 0.0, ins)

    def score(c: Candidate, ref_cv: CVScore) -> None:
        tick(f"cv {'+'.join(c.fit.model.names) or 'none'}")
        c.cv = cross_validate(c.fit, data, units, folds)
        c.gain_nats, c.z = paired_gain(ref_cv, c.cv)

    def confident(c: Candidate) -> str:
        """Why a significant candidate is not a confident cause ("" if it is)."""
        hits = c.fit.model.at_bound(c.fit.x, data, (c.name,))
        if hits:
            e, p, v, b = hits[0]
            return f"estimate at a bound of its search range ({e}.{p} = {v:.4g}, bound {b:.4g})"
        bad = set(noise_inconsistent(c.fit.model, c.fit.x, data, base_resid))
        bad -= set(noise_inconsistent(current.model, current.x, data, base_resid))
        if bad:
            return (
                f"needs noise over {NOISE_RATIO:g}× the residual spread in bins of "
                f"{', '.join(sorted(bad))}"
            )
        return ""

    def in_company(c: Candidate, cands: list[Candidate]) -> Candidate | None:
        """`c` refitted with each of the strongest other candidates: the best pair in which
        both are confident causes and that gains significantly, else None."""
        partners = sorted(
            (o for o in cands if o.name != c.name and o.insample_gain_nats >= SCREEN_NATS),
            key=lambda o: -o.insample_gain_nats,
        )[:PARTNERS]
        best: Fit | None = None
        pair = ""
        for o in partners:
            model = Model.of((*c.fit.model.names, o.name), ranges)
            fit = fit_new(model, data, c.fit, o.name, maxiter=QUICK_ITER)
            fit = optimise(model, data, [fit.x], tol_nats=1e-3)
            if best is None or fit.nll < best.nll:
                best, pair = fit, o.name
        if best is None or best.model.at_bound(best.x, data, (c.name, pair)):
            return None
        bad = set(noise_inconsistent(best.model, best.x, data, base_resid))
        if bad - set(noise_inconsistent(current.model, current.x, data, base_resid)):
            return None
        ins = current.nll - best.nll
        joint = Candidate(f"{c.name}+{pair}", best, None, ins, 0.0, ins)
        score(joint, cur_cv)
        return joint if significant(joint.gain_nats, joint.z) else None

    def paths(fit: Fit, cv: CVScore) -> HeldOutPaths:
        if fit.model.names == tuple(start_effects) and base_paths is not None:
            return base_paths  # the model without it is the baseline the report compares to
        return heldout_paths([fit.model.plant(fx) for fx in cv.fold_x], data, units, folds)

    base_paths = (
        heldout_paths(baseline_plants(data, units, folds, baseline), data, units, folds)
        if not start_effects
        else None
    )

    def drive_step(c: Candidate) -> bool:
        """A grid at the drive's own step is the drive, not an effect (its physical zero):
        its gain only says the log resolves the drive's steps. Noted in the trace."""
        if c.name != "quantisation":
            return False
        q = c.fit.model.split(c.fit.x)["quantisation"]["step_mm"]
        if q > ranges.drive_step * 1.01:
            return False
        c.rejected = f"the drive's own step ({q:.4g} mm): not an effect"
        return True

    seen: dict[tuple[str, ...], bool] = {}

    def unseen_cycle(c: Candidate) -> bool:
        """A cycle within the span of positions that the periodicity test (whole cycles) does
        not see in the current model is a chance of the period search, not added (noted in the
        trace); a partial cycle over the stroke has no such test."""
        if c.name != "periodic":
            return False
        per = c.fit.model.split(c.fit.x)["periodic"]["period_mm"]
        if per > ranges.x_span:
            return False
        key = current.model.names
        if key not in seen:
            seen[key] = periodic_seen(current, data)
        if seen[key]:
            return False
        c.rejected = f"a {per:.3g} mm cycle the periodicity test does not see: not added"
        return True

    def z_crit(name: str) -> float:
        return Z_CRIT_FLAGGED_AR1 if name == "ar1" else Z_CRIT

    while True:
        # a short fit of every candidate screens; the contenders are then fitted to the end;
        # ar1 only while the Ljung–Box test flags the current model (no autocorrelation seen,
        # none to explain: a chance correlation of the noise is not an effect)
        offered = [n for n in candidates if n not in current.model.names]
        if "ar1" in offered and not autocorrelated(current, data):
            offered.remove("ar1")

        def screen(n: str, ref: Fit = current) -> Candidate:
            return fit_candidate((*ref.model.names, n), n, ref, maxiter=QUICK_ITER)

        cands = pmap(screen, offered)  # independent fits: on every core

        def contender(c: Candidate, top: float, slack: float = 1.0) -> bool:
            behind = top - c.insample_gain_nats
            return c.insample_gain_nats >= SCREEN_NATS / slack and not (
                behind > slack * SCREEN_BEHIND_NATS and behind > slack * SCREEN_BEHIND_FRAC * top
            )

        trace.append({"step": "forward", "from": list(current.model.names)})
        # a rejected candidate never ends the round: the others are screened again without it
        # (a candidate far behind a rejected one is not far behind the true cause), and a
        # rejected one is judged again in the model it would join (with a strong partner)
        accepted: Candidate | None = None
        out_now: set[str] = set()
        full_done: set[str] = set()
        rej_gain = 0.0
        while accepted is None:
            pool = [c for c in cands if c.name not in out_now]
            if not pool:
                break
            top = max(c.insample_gain_nats for c in pool)
            todo = [
                i
                for i, c in enumerate(cands)
                if c.name not in out_now
                and c.name not in full_done
                and contender(c, top, slack=2.0)
            ]
            fulls = pmap(
                lambda c: optimise(c.fit.model, data, [c.fit.x], tol_nats=1e-3),
                [cands[i] for i in todo],
            )
            for i, full in zip(todo, fulls, strict=True):
                c = cands[i]
                full_done.add(c.name)
                if full.nll < c.fit.nll:
                    gain = current.nll - full.nll
                    cands[i] = Candidate(c.name, full, None, gain, 0.0, gain)
            pool = [c for c in cands if c.name not in out_now]
            top = max(c.insample_gain_nats for c in pool)
            for c in pool:
                if c.cv is None and contender(c, top):
                    score(c, cur_cv)
            sig = [
                c
                for c in pool
                if c.cv is not None
                and significant(c.gain_nats, c.z, z_crit(c.name))
                and not drive_step(c)
                and not unseen_cycle(c)
            ]
            if not sig:
                break
            # a weak candidate does not stand in for a much stronger rejected one (it would be
            # a confident wrong cause for what the rejected one was pointing at)
            sig = [c for c in sig if c.gain_nats >= STAND_IN_SHARE * rej_gain]
            if not sig:
                break
            for c in _simplest_first(sig):
                why = confident(c)
                if not why:
                    accepted = c
                    break
                joint = in_company(c, cands)
                if joint is not None:
                    accepted = joint
                    break
                c.rejected = why
                out_now.add(c.name)
                rej_gain = max(rej_gain, c.gain_nats)
                rejections.append(
                    Rejection(c.name, c.fit.model.split(c.fit.x)[c.name], why, c.gain_nats, c.z)
                )
        trace[-1]["candidates"] = [c.summary() for c in cands]
        if accepted is None:
            scored = [c for c in cands if c.cv is not None] or cands
            closest = max(
                scored,
                key=lambda c: (
                    c.cv is not None,
                    c.gain_nats if c.cv is not None else c.insample_gain_nats,
                ),
                default=None,
            )
            break
        assert accepted.cv is not None
        trace[-1]["added"] = accepted.name
        for o in cands:  # what the log cannot tell from the chosen one
            if o is accepted or o.cv is None or not significant(o.gain_nats, o.z, z_crit(o.name)):
                continue
            g, z = paired_gain(o.cv, accepted.cv)
            if abs(z) < TIE_Z:
                names = [accepted.name, o.name]
                ties.append(
                    {
                        "effects": names,
                        "chosen": accepted.name,
                        "gain_difference_nats": g,
                        "z": z,
                        "separate_by": excitation_hint(data, names),
                    }
                )
        current, cur_cv = accepted.fit, accepted.cv

    # backward: drop an effect the others make redundant, or whose presence makes a held-out
    # gain metric worse than the model without it (then it is not a confident cause)
    changed = True
    while changed and len(current.model.names) > len(start_effects):
        changed = False
        cur_paths: HeldOutPaths | None = None

        def without(n: str, ref: Fit = current) -> Candidate:
            return fit_candidate(tuple(m for m in ref.model.names if m != n), n, ref)

        names = [n for n in current.model.names if n not in start_effects]
        # each fitted at once (one a core), then judged in turn
        for n, c in zip(names, pmap(without, names), strict=True):
            score(c, cur_cv)
            assert c.cv is not None
            keep, z = paired_gain(c.cv, cur_cv)  # what keeping `n` gains over dropping it
            trace.append(
                {
                    "step": "backward",
                    "effect": n,
                    "keep_gain_nats": round(keep, 3),
                    "z": round(z, 2),
                }
            )
            flagged = n == "ar1" and autocorrelated(c.fit, data)
            if not significant(keep, z, Z_CRIT_FLAGGED_AR1 if flagged else Z_CRIT):
                trace[-1]["dropped"] = True
                current, cur_cv, changed = c.fit, c.cv, True
                break
            if cur_paths is None:
                cur_paths = paths(current, cur_cv)
            # the noise scale of a typical step (with a spread model, not its floor)
            sigma = float(np.median(current.model.terms(current.x, data).sigma[data.moving]))
            # noise effects leave the marginal distribution of d − u (nearly) as the Student-t
            # noise had it: W1 cannot judge them; the likelihood and spread tests do
            worse = worse_metrics(
                paths(c.fit, c.cv), cur_paths, sigma, check_w1=n not in NOISE_EFFECTS
            )
            if worse:
                why = "; ".join(worse)
                trace[-1]["dropped"] = True
                trace[-1]["rejected"] = why
                rejections.append(Rejection(n, current.model.split(current.x)[n], why, keep, z))
                current, cur_cv, changed = c.fit, c.cv, True
                break
    # a rejection the search later overturned (the effect joined with a partner) is not one
    rejections = [r for r in rejections if r.effect not in current.model.names]
    ties = [t for t in ties if t["chosen"] in current.model.names]
    return Selection(current, cur_cv, base_cv, units, folds, trace, rejections, closest, ties)


def _simplest_first(sig: list[Candidate]) -> list[Candidate]:
    """By held-out gain, except that an equally good simpler effect (not significantly worse
    than the best) goes first."""
    order = sorted(sig, key=lambda c: -c.gain_nats)
    best = order[0]
    for c in sorted(sig, key=lambda c: c.fit.model.n_effect_params):
        assert c.cv is not None and best.cv is not None
        _g, z = paired_gain(c.cv, best.cv)
        if c.fit.model.n_effect_params < best.fit.model.n_effect_params and z < 1.0:
            order.remove(c)
            order.insert(0, c)
            break
    return order


def bootstrap(
    fit: Fit, data: StepData, units: Units, n_boot: int, seed: int, progress: Progress | None = None
) -> np.ndarray:
    """Parameter replicates from refits on units (runs, or blocks of steps within runs: a
    block bootstrap) resampled with replacement.

    Every parameter is refitted, the noise's too (a spread's step ratio trades against the
    noise floor: with sigma held, its replicates missed that direction), and each refit is
    converged (`BOOT_TOL_NATS`): a refit stopped early stays near the estimate it started
    from, and its replicates understate the spread along a likelihood's narrow valleys (a
    cycle's period and phase, a depth friction's entry and slope)."""
    rng = np.random.default_rng(seed + 7919)
    out = np.empty((n_boot, fit.x.size))
    refit = _NewtonRefit.of(fit, data, units)
    for b in range(n_boot):
        if progress:
            progress("bootstrap")
        w = units.weights(rng.integers(0, units.n_units, units.n_units))
        x = refit(w) if refit is not None and refit.useful else None
        if x is None:  # not converged by Newton steps: L-BFGS-B from the estimate
            x = optimise(
                fit.model, data, [fit.x], w, maxiter=BOOT_MAXITER, tol_nats=BOOT_TOL_NATS
            ).x
        out[b] = x
    return out


@dataclass
class _NewtonRefit:
    """Bootstrap refits by Newton steps through one curvature matrix: the outer product of
    the per-unit scores at the estimate (each replicate only reweights the units, so the
    estimate's curvature serves all of them), finite-difference gradients of the replicate's
    likelihood, each step halved until it gains. On the bench's 20,000-step log 58 of 60
    replicates converge so, at less than half the plant evaluations of converged L-BFGS-B
    refits; one that does not (a kink, a bound) returns None and is refitted by L-BFGS-B.
    With few units (10 runs) the outer product is a poor curvature and the steps zigzag:
    after more failures than successes (beyond 2) the rest go to L-BFGS-B directly."""

    fit: Fit
    data: StepData
    free: np.ndarray  # indices of the parameters refitted (not a step grid's)
    curv: np.ndarray  # curvature of the likelihood in scaled units
    converged: int = 0
    failed: int = 0

    @property
    def useful(self) -> bool:
        return self.failed <= self.converged + 2

    @classmethod
    def of(cls, fit: Fit, data: StepData, units: Units) -> _NewtonRefit | None:
        model, x = fit.model, fit.x
        free = np.flatnonzero(~model.piecewise)
        if not free.size:
            return None
        per_unit = model.terms(x, data).unit_nll(data, None, units.unit_of, units.n_units)
        scores = np.zeros((units.n_units, free.size))
        for j, i in enumerate(free):
            y = x.copy()
            h = cls._step(model, x, int(i))
            y[i] += h
            moved = model.terms(y, data).unit_nll(data, None, units.unit_of, units.n_units)
            scores[:, j] = (moved - per_unit) / (h / model.scales[i])
        scores -= scores.mean(axis=0)  # scores about their mean: the estimate's own gradient
        return cls(fit, data, free, scores.T @ scores)

    @staticmethod
    def _step(model: Model, x: np.ndarray, i: int) -> float:
        """A forward-difference step of parameter i (backward at its upper bound)."""
        h = NEWTON_EPS * model.scales[i]
        return h if x[i] + h <= model.hi[i] else -h

    def _newton(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The Newton step (scaled units) over the parameters not held at a bound by their
        gradient (a Gaussian noise's df at its upper bound), flat directions left alone."""
        model = self.fit.model
        xf, lo, hi = x[self.free], model.lo[self.free], model.hi[self.free]
        on = ~(((xf <= lo) & (g > 0)) | ((xf >= hi) & (g < 0)))
        step = np.zeros(g.size)
        if not on.any():
            return step
        vals, vecs = np.linalg.eigh(self.curv[np.ix_(on, on)])
        keep = vals > NEWTON_RCOND * max(float(vals.max()), 1e-300)
        step[on] = -((vecs[:, keep] / vals[keep]) @ (vecs[:, keep].T @ g[on]))
        return step

    def _gradient(self, x: np.ndarray, f: float, w: np.ndarray) -> np.ndarray:
        model = self.fit.model
        g = np.empty(self.free.size)
        for j, i in enumerate(self.free):
            y = x.copy()
            h = self._step(model, x, int(i))
            y[i] += h
            g[j] = (model.nll(y, self.data, w) - f) / (h / model.scales[i])
        return g

    def __call__(self, w: np.ndarray) -> np.ndarray | None:
        x = self._refit(w)
        if x is None:
            self.failed += 1
        else:
            self.converged += 1
        return x

    def _refit(self, w: np.ndarray) -> np.ndarray | None:
        model, data = self.fit.model, self.data
        x = self.fit.x.copy()
        f = model.nll(x, data, w)
        for _ in range(NEWTON_STEPS):
            step = self._newton(x, self._gradient(x, f, w)) * model.scales[self.free]
            t = 1.0
            while True:
                y = x.copy()
                y[self.free] += t * step
                y = model.clip(y)
                fy = model.nll(y, data, w)
                if fy <= f:
                    break
                t *= 0.5
                if t < NEWTON_MIN_SHRINK:
                    return None
            gained = f - fy
            x, f = y, fy
            if gained < BOOT_TOL_NATS:
                return x
        return None
