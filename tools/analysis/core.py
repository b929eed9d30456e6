"""`analyze(data)`: baseline diagnostics → effect selection → extended plant → held-out gain,
and what remains unexplained (with the closest library effect and why it was not accepted)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from firmware_shims.world.plant import (
    EFFECT_TYPES,
    NOISE_EFFECTS,
    PlantSpec,
    baseline_plant,
    make_effect,
    simulate_runs,
)
from tools.analysis.data import StepData, Units
from tools.analysis.diagnostics import Diagnostics, diagnose
from tools.analysis.fit import (
    NOISE_RATIO,
    CVScore,
    Fit,
    Progress,
    Rejection,
    Selection,
    cross_validate,
    noise_inconsistent,
    optimise,
    select,
)
from tools.analysis.model import Model, nll_terms
from tools.analysis.parallel import in_parent, pmap
from tools.analysis.replicates import parallel_bootstrap
from tools.analysis.schema import EffectReport, Metrics, Noise, Scheme, Unexplained

GAUSSIAN_DF = 100.0  # a fitted df above this is written to the plant file as Gaussian


@dataclass
class HeldOut:
    """Per-fold held-out predictions of one model (concatenated over folds)."""

    eta: list[np.ndarray] = field(default_factory=list)
    nll: list[float] = field(default_factory=list)
    meas_err: list[np.ndarray] = field(default_factory=list)
    sim_err: list[np.ndarray] = field(default_factory=list)
    end_err: list[np.ndarray] = field(default_factory=list)
    det: np.ndarray | None = None  # per step: predicted det from the fold that held it out

    def metrics(self, n_runs: int) -> Metrics:
        eta = np.concatenate(self.eta)
        meas, sim = np.concatenate(self.meas_err), np.concatenate(self.sim_err)
        return Metrics(
            rmse_mm=float(np.sqrt(np.mean(eta**2))),
            mae_mm=float(np.mean(np.abs(eta))),
            nll_per_step=float(np.sum(self.nll) / max(eta.size, 1)),
            wasserstein_mm=float(stats.wasserstein_distance(meas, sim)),
            ks=float(stats.ks_2samp(meas, sim).statistic),
            end_error_rmse_mm=float(np.sqrt(np.mean(np.concatenate(self.end_err) ** 2))),
            n_steps=int(eta.size),
            n_runs=n_runs,
        )


def plant_terms(plant: PlantSpec, data: StepData):
    """Likelihood terms of a plant file on the log (Gaussian or Student-t as it says)."""
    return nll_terms(
        list(plant.effects), plant.sigma_mm, plant.noise_df, data, gaussian=plant.noise_df is None
    )


def plant_innovations(plant: PlantSpec, data: StepData) -> tuple[np.ndarray, np.ndarray]:
    """(det, innovation) of a plant file on data: what it predicts and what it leaves."""
    t = plant_terms(plant, data)
    return t.det0, t.eta0


def score_plant(
    plant: PlantSpec, data: StepData, units: Units, test: np.ndarray, out: HeldOut, seed: int
) -> None:
    w = units.weights(test)
    sel = (w > 0) & data.moving
    t = plant_terms(plant, data)
    out.eta.append(t.eta0[sel])
    out.nll.append(float(t.unit_nll(data, w, units.unit_of, units.n_units)[test].sum()))
    out.meas_err.append((data.d_mm - data.u_mm)[sel])
    d_sim = simulate_runs(
        plant,
        data.u_mm,
        data.v_mm_s,
        data.start_mm,
        data.layout,
        np.random.default_rng(seed),
        data.carried,
    )
    out.sim_err.append((d_sim - data.u_mm)[sel])
    per_unit = np.bincount(units.unit_of, weights=data.d_mm - t.det0, minlength=units.n_units)
    out.end_err.append(per_unit[test])
    if out.det is None:
        out.det = np.zeros(data.n_steps)
    out.det[w > 0] = t.det0[w > 0]


def to_plant(fit: Fit, description: str = "") -> PlantSpec:
    spec = fit.model.plant(fit.x, description)
    if spec.noise_df is not None and spec.noise_df >= GAUSSIAN_DF:
        spec = spec.model_copy(update={"noise_df": None})
    return spec


@dataclass
class AnalysisResult:
    data: StepData
    selection: Selection
    extended_plant: PlantSpec
    baseline_desc: str
    effects: list[EffectReport]
    noise: Noise
    baseline: Metrics
    extended: Metrics
    gain: dict[str, float]
    diag_baseline: Diagnostics
    diag_extended: Diagnostics
    baseline_resid: np.ndarray
    extended_resid: np.ndarray
    held_base: HeldOut
    held_ext: HeldOut
    folds: list[np.ndarray]
    scheme: Scheme
    rejections: list[Rejection]
    details: list[Unexplained]

    @property
    def unexplained_by(self) -> list[str]:
        return [u.diagnostic for u in self.details]

    @property
    def unexplained(self) -> bool:
        return bool(self.details)


def _ci(fit: Fit, reps: np.ndarray, widen: float) -> dict[str, dict[str, tuple[float, float]]]:
    """Percentile intervals of the bootstrap replicates, widened about the estimate by the
    small-sample factor `widen` (t over normal quantile for the number of units).

    The percentiles are the unbiased order-statistic estimates (positions p·(B + 1) of B
    replicates): the span between linearly interpolated ones holds on average only
    0.95·(B − 1)/(B + 1) of the distribution, 90 % for B = 40."""
    out: dict[str, dict[str, tuple[float, float]]] = {}
    est = fit.model.split(fit.x)
    canon = [fit.model.split(r) for r in reps]
    for name in fit.model.names:
        cls = EFFECT_TYPES[name]
        signed = {ph: sg for sg, ph in cls.sign_folds}
        for p in est[name]:
            vals = np.array([c[name][p] for c in canon])
            e = est[name][p]
            if p in cls.circular:
                # centre the replicates on the estimate, after folding a signed partner's
                # negative value into the phase as the plant file does
                cyc = cls.cycle(p, est[name])
                if p in signed:
                    sg = np.array([c[name][signed[p]] for c in canon])
                    vals = vals + np.where(sg * est[name][signed[p]] < 0, 0.5 * cyc, 0.0)
                vals = e + (vals - e + 0.5 * cyc) % cyc - 0.5 * cyc
            if p in dict(cls.sign_folds):
                vals = np.abs(vals) * np.sign(e or 1.0)
            lo, hi = np.percentile(vals, [2.5, 97.5], method="weibull") if vals.size else (e, e)
            lo, hi = e - widen * (e - lo), e + widen * (hi - e)
            out.setdefault(name, {})[p] = (float(lo), float(hi))
    return out


def _canonical(
    name: str, params: dict[str, float], ci: dict[str, tuple[float, float]]
) -> EffectReport:
    """The effect in the plant file's canonical form, its intervals moved with it."""
    cls = EFFECT_TYPES[name]
    cp = make_effect(name, **params).params()
    ci = dict(ci)
    for p in cls.circular:
        shift = cp[p] - params[p]
        lo, hi = ci[p]
        ci[p] = (lo + shift, hi + shift)
    for sg, _ in cls.sign_folds:
        if params[sg] < 0:
            lo, hi = ci[sg]
            ci[sg] = (-hi, -lo)
    return EffectReport(name=name, params=cp, ci95=ci)


def _degenerate(fit: Fit, ci: dict[str, dict[str, tuple[float, float]]]) -> list[str]:
    """Effects with a zero-width bootstrap interval: the fit never moved them (not a step
    grid: its likelihood is piecewise constant, a sharp grid is identified exactly)."""
    out = []
    for n, ps in ci.items():
        if EFFECT_TYPES[n].piecewise:
            continue
        for p, (lo, hi) in ps.items():
            d = next(d for d in fit.model.defs if d.effect == n and d.name == p)
            if hi - lo <= 1e-6 * max(d.scale, 1e-12):
                out.append(f"{n}.{p}")
    return out


def diagnostic_variable(key: str) -> str:
    """The variable a diagnostic key tests against (`kruskal_step_mm` → `step_mm`)."""
    fixed = {
        "ljung_box": "previous residuals (lags within runs)",
        "bias": "every step",
        "periodicity": "position_mm (periodogram)",
        "tails": "every step (one-sided tail events)",
    }
    if key in fixed:
        return fixed[key]
    return key.partition("_")[2] or key


def _explain(
    diag: Diagnostics, rejections: list[Rejection], sel: Selection, noise_bins: list[str]
) -> list[Unexplained]:
    """What remains, each with the variable it shows against, the closest library effect and
    why it was not accepted."""
    if rejections:
        rej = max(rejections, key=lambda r: r.gain_nats)
        closest, why = rej.effect, rej.reason
    elif sel.closest is not None:
        c = sel.closest
        closest = c.name
        if c.cv is None:
            why = f"in-sample gain {c.insample_gain_nats:.3g} nats too small to be cross-validated"
        else:
            why = (
                f"held-out gain {c.gain_nats:.3g} nats, z {c.z:.2g}: not significant "
                "(needs > 4 nats and z > 3)"
            )
    else:
        closest, why = None, "every library effect is in the model"
    ps = diag.p_values()
    keys = diag.structure()
    out = []
    for k in keys:
        out.append(
            Unexplained(
                diagnostic=k,
                variable=diagnostic_variable(k),
                p_value=ps[k],
                closest_effect=closest,
                why_not=why,
            )
        )
    for var in noise_bins:
        out.append(
            Unexplained(
                diagnostic=f"noise_consistency_{var}",
                variable=var,
                p_value=None,
                closest_effect=closest,
                why_not=(
                    f"the model's noise exceeds {NOISE_RATIO:g}× the baseline "
                    f"residual spread in a bin of {var}; " + why
                ),
            )
        )
    if rejections and not out:
        # a library effect gained on held-out data but was not accepted: structure remains
        # even where no single diagnostic passes the family-wise level; name the strongest
        k, p = diag.strongest()
        out.append(
            Unexplained(
                diagnostic=k,
                variable=diagnostic_variable(k),
                p_value=p,
                closest_effect=closest,
                why_not=why,
            )
        )
    return out


def _ext_diagnostics(fit: Fit, data: StepData) -> Diagnostics:
    """The diagnostics of a fitted model's innovations (standardised by its spread, if any)."""
    scale = fit.model.terms(fit.x, data).sigma if "spread" in fit.model.names else None
    resid = fit.model.innovations(fit.x, data)
    return diagnose(resid, data, int("ar1" in fit.model.names), scale)


def _mean_before_noise(final: Fit, data: StepData, keep: tuple[str, ...]) -> tuple[list[str], str]:
    """Effects that only reshape the noise (ar1, spread) are found only once the mean is
    right: while a location diagnostic remains significant they are named as the closest
    effects of what is unexplained, not found. Returns (effects to drop, why)."""
    noise = [n for n in final.model.names if n in NOISE_EFFECTS]
    loc = _ext_diagnostics(final, data).location() if noise else []
    if not loc:
        return [], ""
    why = (
        f"only reshapes the noise while the mean model is wrong ({loc[0]} remains "
        "significant): closest, not found"
    )
    return noise, why


def _tails_before_mean(final: Fit, data: StepData, keep: tuple[str, ...]) -> tuple[list[str], str]:
    """While the noise needs tails heavier than the Student-t allows (df pinned at its lower
    bound) and they fall on one side (the tail-balance test), the likelihood pulls the typical
    step towards them, and a small loss imitates that pull: an effect (but the given
    baseline's, `keep`) that moves the typical step by less than the noise scale (the 90th
    percentile of what it changes in the deterministic response, the others held) is named as
    the closest of what is unexplained, not found. An effect moving steps by more than the
    noise is no such pull: it stays, and the tails leave the log unexplained with their own
    diagnostic."""
    names = [n for n in final.model.names if n not in keep]
    i_df = final.model.index("noise", "log_df")
    if not names or final.x[i_df] > final.model.lo[i_df] + 1e-4:
        return [], ""
    diag = _ext_diagnostics(final, data)
    if diag.tails_p >= diag.threshold:
        return [], ""
    t = final.model.terms(final.x, data)
    m = data.moving
    sigma = float(np.median(t.sigma[m]))
    params = final.model.split(final.x)
    drop = []
    for n in names:
        rest = Model.of([k for k in final.model.names if k != n], final.model.ranges)
        det = rest.terms(rest.join(params), data).det0
        if float(np.quantile(np.abs(det - t.det0)[m], 0.9)) < sigma:
            drop.append(n)
    why = (
        f"the noise needs one-sided tails heavier than a Student-t with df "
        f"{float(np.exp(final.model.lo[i_df])):g} (tail balance p {diag.tails_p:.2g}): an "
        "effect smaller than the noise cannot be told from their pull on the typical step: "
        "closest, not found"
    )
    return drop, why


def _refit_without(
    final: Fit,
    drop: list[str],
    why: str,
    data: StepData,
    units: Units,
    folds: list[np.ndarray],
    rejections: list[Rejection],
) -> tuple[Fit, CVScore]:
    """The model refitted without `drop`, each listed as rejected for `why`."""
    params = final.model.split(final.x)
    rejections.extend(Rejection(n, params[n], why, 0.0, 0.0) for n in drop)
    model = Model.of([n for n in final.model.names if n not in drop], final.model.ranges)
    final = optimise(model, data, [model.join(params)])
    return final, cross_validate(final, data, units, folds)


def _in_parent_only(progress: Progress) -> Progress:
    def tick(msg: str) -> None:
        if in_parent():
            progress(msg)

    return tick


def analyze(
    data: StepData,
    baseline: PlantSpec | None = None,
    *,
    k_folds: int = 5,
    n_boot: int = 100,
    seed: int = 0,
    progress: Progress | None = None,
    candidates: tuple[str, ...] | None = None,
) -> AnalysisResult:
    """The whole analysis of one step log (see docs/analysis.md)."""
    if data.n_runs < 1 or int(data.moving.sum()) == 0:
        raise ValueError("the step log holds no moving steps")
    if progress is not None:  # a worker's fits tick its own copy of the bar: the parent's
        progress = _in_parent_only(progress)
    start = tuple(e.name for e in baseline.effects) if baseline else ()
    kw = {"candidates": candidates} if candidates else {}
    sel = select(
        data, start, k_folds=k_folds, seed=seed, progress=progress, baseline=baseline, **kw
    )
    units, folds = sel.units, sel.folds
    rejections = list(sel.rejections)
    final, final_cv = sel.final, sel.final_cv
    for rule in (_mean_before_noise, _tails_before_mean):
        drop, why = rule(final, data, start)
        if drop:
            final, final_cv = _refit_without(final, drop, why, data, units, folds, rejections)
    widen = float(stats.t.ppf(0.975, max(units.n_units - 1, 1)) / stats.norm.ppf(0.975))
    reps = (
        parallel_bootstrap(final, data, units, n_boot, seed, progress)
        if n_boot > 0
        else final.x[None, :]
    )
    ci = _ci(final, reps, widen)
    if n_boot > 0:
        degenerate = _degenerate(final, ci)
        while degenerate and final.model.names:
            why = f"degenerate bootstrap interval ({degenerate[0]} never moved)"
            final, final_cv = _refit_without(
                final, [degenerate[0].split(".")[0]], why, data, units, folds, rejections
            )
            reps = parallel_bootstrap(final, data, units, n_boot, seed, progress)
            ci = _ci(final, reps, widen)
            degenerate = _degenerate(final, ci)
    params = final.model.split(final.x)
    effects = [_canonical(n, params[n], ci[n]) for n in final.model.names]
    plant = to_plant(final, "extended by rcs analyze")
    noise = Noise(sigma_mm=plant.sigma_mm, df=plant.noise_df)

    # held-out comparison on the same folds the selection used
    hb, he = HeldOut(), HeldOut()
    for i, (f, fx) in enumerate(zip(folds, final_cv.fold_x, strict=True)):
        if baseline is None:
            train = (units.weights(f) == 0) & data.moving
            r = (data.d_mm - data.u_mm)[train]
            base_f = baseline_plant(float(np.sqrt(np.mean(r**2))))
        else:
            base_f = baseline
        score_plant(base_f, data, units, f, hb, seed + 1 + i)
        score_plant(to_plant(Fit(final.model, fx, 0.0)), data, units, f, he, seed + 1 + i)
    mb, me = hb.metrics(data.n_runs), he.metrics(data.n_runs)
    gain = {
        "rmse_mm": mb.rmse_mm - me.rmse_mm,
        "rmse_ratio": me.rmse_mm / mb.rmse_mm if mb.rmse_mm else 1.0,
        "nll_per_step": mb.nll_per_step - me.nll_per_step,
        "wasserstein_mm": mb.wasserstein_mm - me.wasserstein_mm,
        "ks": mb.ks - me.ks,
        "end_error_rmse_mm": mb.end_error_rmse_mm - me.end_error_rmse_mm,
    }
    base_plant = baseline or baseline_plant(
        float(np.sqrt(np.mean((data.d_mm - data.u_mm)[data.moving] ** 2)))
    )
    _, base_resid = plant_innovations(base_plant, data)
    ext_resid = final.model.innovations(final.x, data)
    diag_b, diag_e = pmap(  # independent: one a core
        lambda which: (
            diagnose(base_resid, data, int(base_plant.phi != 0))
            if which == "baseline"
            else _ext_diagnostics(final, data)
        ),
        ["baseline", "extended"],
    )
    noise_bins = noise_inconsistent(final.model, final.x, data, data.d_mm - data.u_mm)
    details = _explain(diag_e, rejections, sel, noise_bins)
    scheme = Scheme(
        cv=units.scheme,
        n_units=units.n_units,
        steps_per_unit=units.block_steps,
        folds=len(folds),
        bootstrap="runs resampled"
        if units.scheme == "runs"
        else f"moving blocks: {units.n_units} blocks of ~{units.block_steps} steps resampled",
        interval_widening=widen,
        description=units.describe(),
    )
    return AnalysisResult(
        data=data,
        selection=sel,
        extended_plant=plant,
        baseline_desc=base_plant.description or "given baseline plant",
        effects=effects,
        noise=noise,
        baseline=mb,
        extended=me,
        gain=gain,
        diag_baseline=diag_b,
        diag_extended=diag_e,
        baseline_resid=base_resid,
        extended_resid=ext_resid,
        held_base=hb,
        held_ext=he,
        folds=folds,
        scheme=scheme,
        rejections=rejections,
        details=details,
    )
