"""Candidate models as parameter vectors: packing, bounds, likelihood, starting points.

A model is a set of effect names (composed in the plant's canonical order) plus the noise:
Student-t innovations (scale `sigma_mm`, grown with step and speed by `spread`, degrees of
freedom `df`) so that a few wild steps cannot masquerade as an effect, and an optional ar1
coefficient. Parameters are optimised in natural units divided by a typical magnitude, so one
finite-difference step suits all.

The likelihood is always evaluated on the whole log (the plant's state runs through every
step, and a run may continue the previous one); cross-validation and the bootstrap weight the
steps instead of cutting the log. Where a chain of runs starts from an unknown play state the
likelihood integrates over it (uniform across the play band, `PLAY_NODES`).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.special import gammaln

from firmware_shims.world.plant import (
    AR1,
    EFFECT_ORDER,
    EFFECT_TYPES,
    NOISE_EFFECTS,
    Periodic,
    PlantEffect,
    PlantSpec,
    Quantisation,
    Spread,
    Stage,
    deterministic_responses,
    make_effect,
)
from firmware_shims.world.plant.effects import (
    AXIS_BOUNDS,
    AXIS_DRIVE_STEP,
    AXIS_LENGTH_UNIT,
    Params,
    in_slot,
    quantise,
)
from tools.analysis.data import StepData

DF_BOUNDS = (2.05, 300.0)
#: deterministic responses a model remembers (by physics parameters): the point of a gradient
#: and its moves of the noise parameters reuse one
RESPONSE_MEMO = 8
#: (effect names, physics parameters) → (the log, its responses): the last RESPONSE_MEMO
_RESPONSES: OrderedDict[tuple[tuple[str, ...], bytes], tuple[StepData, list[np.ndarray]]] = (
    OrderedDict()
)
#: fraction of the gap a chain's first move loses, integrated over (uniform prior)
PLAY_NODES = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)
#: the finest grid looked for by its rounding sawtooth, in noise levels (finer is noise)
GRID_SIGMAS = 1.5
#: a cyclic lead error's period is searched up to this many times the observed span of
#: positions: a partial cycle over the stroke is identifiable from its curvature (a lead error
#: growing along the stroke); beyond, it is a polynomial the span cannot tell from a longer one
PERIOD_SPAN_FACTOR = 4.0
#: the plant file's largest period (`Periodic.period_mm`'s bound)
PERIOD_MAX_MM = float(
    next(m.le for m in Periodic.model_fields["period_mm"].metadata if hasattr(m, "le"))
)


@dataclass(frozen=True)
class ParamDef:
    effect: str
    name: str
    lo: float
    hi: float
    scale: float


@dataclass(frozen=True)
class DataRanges:
    """Observed ranges that bound knees, periods, grids (outside them, unidentifiable), in the
    log's machine unit, and its axis (whose physical bounds and drive step the search keeps)."""

    u_lo: float
    u_hi: float
    v_lo: float
    v_hi: float
    x_lo: float
    x_hi: float
    travel_m: float
    sigma0: float
    axis: str = "translation"

    @property
    def drive_step(self) -> float:
        return AXIS_DRIVE_STEP[self.axis]

    @property
    def unit(self) -> float:
        return AXIS_LENGTH_UNIT[self.axis]

    @property
    def x_span(self) -> float:
        return max(self.x_hi - self.x_lo, self.unit)

    @property
    def period_hi_mm(self) -> float:
        """The longest period searched for a cyclic lead error (within the axis's bound)."""
        hi = min(PERIOD_SPAN_FACTOR * self.x_span, PERIOD_MAX_MM)
        bound = AXIS_BOUNDS[self.axis].get(("periodic", "period_mm"))
        return min(hi, bound[1]) if bound else hi

    @classmethod
    def of(cls, data: StepData) -> DataRanges:
        m = data.moving
        au, av = np.abs(data.u_mm[m]), np.abs(data.v_mm_s[m])
        r = data.d_mm[m] - data.u_mm[m]
        mad = float(np.median(np.abs(r - np.median(r)))) * 1.4826 if r.size else 1e-3
        xs = np.concatenate([data.x_before_mm, data.x_after_mm])
        travel = float(np.abs(data.u_mm).sum()) * 1e-3
        return cls(
            float(np.quantile(au, 0.01)),
            float(np.quantile(au, 0.99)),
            float(np.quantile(av, 0.01)),
            float(np.quantile(av, 0.99)),
            float(xs.min()),
            float(xs.max()),
            max(travel, 1e-3),
            max(mad, 1e-6),
            data.axis,
        )


def param_defs(name: str, rng: DataRanges) -> list[ParamDef]:
    """The search of each parameter of effect `name` (its class's hints) for data `rng`."""
    return [ParamDef(name, n, *lhs) for n, lhs in EFFECT_TYPES[name].axis_search(rng).items()]


def student_t_nll(eta: np.ndarray, sigma: np.ndarray | float, df: float) -> np.ndarray:
    c = gammaln(0.5 * (df + 1.0)) - gammaln(0.5 * df) - 0.5 * np.log(df * np.pi)
    if isinstance(sigma, np.ndarray):
        return 0.5 * (df + 1.0) * np.log1p((eta / sigma) ** 2 / df) - c + np.log(sigma)
    # a scalar scale (the inner loop of every fit): in place, one temporary
    t = np.divide(eta, sigma)
    np.square(t, out=t)
    t /= df
    np.log1p(t, out=t)
    t *= 0.5 * (df + 1.0)
    t -= c
    t += np.log(sigma)
    return t


def gaussian_nll(eta: np.ndarray, sigma: np.ndarray | float) -> np.ndarray:
    return 0.5 * (eta / sigma) ** 2 + np.log(sigma) + 0.5 * np.log(2.0 * np.pi)


@dataclass
class Terms:
    """Per-step NLL under the first play state, and for the other states the steps whose
    innovation differs and their NLL difference (the play mixture, per chain)."""

    nll0: np.ndarray
    eta0: np.ndarray
    det0: np.ndarray
    sigma: np.ndarray
    deltas: list[tuple[np.ndarray, np.ndarray]]

    def unit_nll(
        self, data: StepData, w: np.ndarray | None, unit_of: np.ndarray, n_units: int
    ) -> np.ndarray:
        wt = np.ones(data.n_steps) if w is None else w
        out = np.bincount(unit_of, weights=wt * self.nll0, minlength=n_units)
        if not self.deltas:
            return out
        cl = data.chains.layout
        s = np.zeros((len(self.deltas) + 1, cl.n_runs))
        for k, (idx, dn) in enumerate(self.deltas, start=1):
            s[k] = np.bincount(cl.run_of[idx], weights=wt[idx] * dn, minlength=cl.n_runs)
        lo = s.min(axis=0)  # −logsumexp(−s) without scipy's per-call overhead (inner loop)
        corr = lo - np.log(np.exp(lo[None, :] - s).sum(axis=0)) + np.log(s.shape[0])
        # the chain's correction goes to the unit of its first weighted step
        big = np.iinfo(np.int64).max
        first_w = np.minimum.reduceat(np.where(wt > 0, np.arange(wt.size), big), cl.first)
        ok = (first_w < big) & (corr != 0)
        out += np.bincount(unit_of[first_w[ok]], weights=corr[ok], minlength=n_units)
        return out

    def total(self, data: StepData, w: np.ndarray | None = None) -> float:
        base = float(self.nll0.sum() if w is None else (w * self.nll0).sum())  # no BLAS
        if not self.deltas:
            return base
        cl = data.chains.layout
        s = np.zeros((len(self.deltas) + 1, cl.n_runs))
        for k, (idx, dn) in enumerate(self.deltas, start=1):
            wd = dn if w is None else w[idx] * dn
            s[k] = np.bincount(cl.run_of[idx], weights=wd, minlength=cl.n_runs)
        lo = s.min(axis=0)
        corr = lo - np.log(np.exp(lo[None, :] - s).sum(axis=0)) + np.log(s.shape[0])
        return base + float(corr.sum())


def responses(effects: list, data: StepData) -> list[np.ndarray]:
    """The deterministic response of the plant's physics (not its noise effects) on the log,
    for each initial play state the likelihood integrates over."""
    physics = [e for e in effects if e.name not in NOISE_EFFECTS]
    play = in_slot(effects, Stage.PLAY)
    lost = PLAY_NODES if play is not None and play.active else (0.0,)
    return deterministic_responses(
        data.u_mm, data.v_mm_s, data.start_mm, physics, data.layout, data.carried, lost
    )


def nll_terms(
    effects: list,
    sigma_mm: float,
    df: float | None,
    data: StepData,
    gaussian: bool = False,
    dets: list[np.ndarray] | None = None,
) -> Terms:
    """The likelihood of a plant (typed or fast effects) on the whole log; `dets` its
    `responses` when the caller has them."""
    if dets is None:
        dets = responses(effects, data)
    ar = next((e for e in effects if isinstance(e, AR1)), None)
    phi = float(ar.phi) if ar is not None else 0.0
    prev = data.prev

    def innov(det: np.ndarray) -> np.ndarray:
        r = data.d_mm - det
        if phi:
            r = r - phi * np.where(prev >= 0, r[np.maximum(prev, 0)], 0.0)
        return r

    sig: np.ndarray | float = max(sigma_mm, 1e-12)  # a scalar unless the noise has a spread
    sp = next((e for e in effects if isinstance(e, Spread)), None)
    if sp is not None:
        sig = np.maximum(sp.scale_mm(sig, data.u_mm, data.v_mm_s), 1e-12)

    def nll(eta: np.ndarray, s: np.ndarray | float) -> np.ndarray:
        if gaussian or df is None:
            return gaussian_nll(eta, s)
        return student_t_nll(eta, s, df)

    mov = data.moving
    det0 = dets[0]
    eta0 = innov(det0)
    nll0 = np.where(mov, nll(eta0, sig), 0.0)
    deltas = []
    nxt = data.next_moving if phi else None
    for det in dets[1:]:
        idx = np.flatnonzero(det != det0)  # only a chain's first steps differ
        if phi and idx.size:  # and, through ar1, the step after each
            assert nxt is not None
            idx = np.union1d(idx, nxt[idx][nxt[idx] >= 0])
        idx = idx[mov[idx]]
        if not idx.size:
            continue
        r = data.d_mm[idx] - det[idx]
        if phi:
            p = prev[idx]
            pi = np.maximum(p, 0)
            r = r - phi * np.where(p >= 0, data.d_mm[pi] - det[pi], 0.0)
        deltas.append((idx, nll(r, sig[idx] if isinstance(sig, np.ndarray) else sig) - nll0[idx]))
    sig_steps = np.broadcast_to(sig, (data.n_steps,))
    return Terms(nll0, eta0, dets[0], sig_steps, deltas)


@dataclass(frozen=True)
class Model:
    """Effects (canonical order) + noise. Vector = effect params, log sigma, log df."""

    names: tuple[str, ...]
    ranges: DataRanges

    @classmethod
    def of(cls, names: tuple[str, ...] | list[str], ranges: DataRanges) -> Model:
        return cls(tuple(sorted(set(names), key=EFFECT_ORDER.index)), ranges)

    @cached_property
    def defs(self) -> list[ParamDef]:
        out = [p for n in self.names for p in param_defs(n, self.ranges)]
        lsig = np.log(self.ranges.sigma0)
        out.append(ParamDef("noise", "log_sigma", lsig - 12.0, lsig + 6.0, 0.3))
        out.append(
            ParamDef(
                "noise", "log_df", float(np.log(DF_BOUNDS[0])), float(np.log(DF_BOUNDS[1])), 0.5
            )
        )
        return out

    @property
    def n_effect_params(self) -> int:
        return len(self.defs) - 2

    @cached_property
    def piecewise(self) -> np.ndarray:
        """Which parameters the likelihood is piecewise constant in (their class says)."""
        return np.array(
            [p.effect != "noise" and p.name in EFFECT_TYPES[p.effect].piecewise for p in self.defs]
        )

    @cached_property
    def scales(self) -> np.ndarray:
        return np.array([p.scale for p in self.defs])

    @cached_property
    def lo(self) -> np.ndarray:
        return np.array([p.lo for p in self.defs])

    @cached_property
    def hi(self) -> np.ndarray:
        return np.array([p.hi for p in self.defs])

    def clip(self, x: np.ndarray) -> np.ndarray:
        return np.clip(x, self.lo, self.hi)

    def index(self, effect: str, name: str) -> int:
        return next(i for i, p in enumerate(self.defs) if p.effect == effect and p.name == name)

    def split(self, x: np.ndarray) -> dict[str, dict[str, float]]:
        out: dict[str, dict[str, float]] = {}
        for p, val in zip(self.defs, x, strict=True):
            out.setdefault(p.effect, {})[p.name] = float(val)
        return out

    def join(self, params: dict[str, dict[str, float]]) -> np.ndarray:
        return np.array([params[p.effect][p.name] for p in self.defs])

    def fast_effects(self, x: np.ndarray) -> list[PlantEffect]:
        """The effects for the plant's vector functions (no validation: inner loop)."""
        parts = self.split(x)
        return [EFFECT_TYPES[n].fast(parts[n]) for n in self.names]

    def plant(self, x: np.ndarray, description: str = "") -> PlantSpec:
        parts = self.split(x)
        effects: list = [make_effect(n, **parts[n]) for n in self.names]
        return PlantSpec(
            sigma_mm=float(np.exp(parts["noise"]["log_sigma"])),
            noise_df=float(np.exp(parts["noise"]["log_df"])),
            effects=effects,
            description=description,
        )

    @cached_property
    def _physics(self) -> np.ndarray:
        """Which parameters the deterministic response depends on (not the noise's)."""
        return np.array(
            [p.effect != "noise" and p.effect not in NOISE_EFFECTS for p in self.defs], dtype=bool
        )

    def responses(self, x: np.ndarray, effects: list, data: StepData) -> list[np.ndarray]:
        """`responses(effects, data)`, remembered for the last few physics parameter vectors:
        a finite-difference gradient moves one parameter at a time, and a move of a noise
        parameter (sigma, df, ar1, spread) leaves the deterministic response as it was."""
        key = (self.names, np.ascontiguousarray(x[self._physics]).tobytes())
        memo = _RESPONSES
        hit = memo.get(key)
        if hit is not None and hit[0] is data:
            memo.move_to_end(key)
            return hit[1]
        dets = responses(effects, data)
        for d in dets:
            d.flags.writeable = False  # shared between calls: never changed in place
        memo[key] = (data, dets)
        if len(memo) > RESPONSE_MEMO:
            memo.popitem(last=False)
        return dets

    def terms(self, x: np.ndarray, data: StepData) -> Terms:
        noise = self.split(x)["noise"]
        effects = self.fast_effects(x)
        return nll_terms(
            effects,
            float(np.exp(noise["log_sigma"])),
            float(np.exp(noise["log_df"])),
            data,
            dets=self.responses(x, effects, data),
        )

    def innovations(self, x: np.ndarray, data: StepData) -> np.ndarray:
        return self.terms(x, data).eta0

    def nll(self, x: np.ndarray, data: StepData, w: np.ndarray | None = None) -> float:
        return self.terms(x, data).total(data, w)

    def at_bound(
        self, x: np.ndarray, data: StepData | None = None, names: tuple[str, ...] | None = None
    ) -> list[tuple[str, str, float, float]]:
        """Effect parameters at a bound of their search range: (effect, name, value, bound).

        Judged in the estimate's own units: a parameter is at a bound when the bound lies
        within two standard errors of it (from the likelihood's curvature along it), never by
        a fraction of a wide range. A strength at its physical zero (its class's
        `natural_zero`) means the effect is absent, not a bound hit; circular parameters
        (phases) are never at a bound. Without
        `data` only an estimate exactly at a bound is reported."""
        out = []
        f0: float | None = None
        for i, p in enumerate(self.defs):
            if p.effect == "noise" or p.name in EFFECT_TYPES[p.effect].circular:
                continue
            if names is not None and p.effect not in names:
                continue
            v = float(x[i])
            cands = [(p.hi, v - p.hi)]
            if p.name not in EFFECT_TYPES[p.effect].natural_zero:
                cands.append((p.lo, v - p.lo))
            b, dist = min(cands, key=lambda c: abs(c[1]))
            d = abs(dist)
            if d <= 1e-9 * max(p.scale, 1e-12):
                out.append((p.effect, p.name, v, b))
                continue
            if p.name in EFFECT_TYPES[p.effect].piecewise:  # no curvature to read
                if d <= 0.005 * (p.hi - p.lo):
                    out.append((p.effect, p.name, v, b))
                continue
            if data is None:
                continue
            if f0 is None:
                f0 = self.nll(x, data)
            h = min(0.5 * d, 0.05 * p.scale)
            y = x.copy()
            y[i] = v + h
            fp = self.nll(y, data)
            y[i] = v - h
            fm = self.nll(y, data)
            curv = (fp - 2.0 * f0 + fm) / (h * h)
            se = 1.0 / np.sqrt(curv) if curv > 0 else np.inf
            if d < 2.0 * se and d < 0.25 * (p.hi - p.lo):
                out.append((p.effect, p.name, v, b))
        return out


def periodogram_start(
    resid: np.ndarray,
    data: StepData,
    ranges: DataRanges,
    max_steps: int = 2000,
    longest_mm: float | None = None,
) -> tuple[float, float, float, float, int]:
    """Best period for a cyclic lead error by least squares on Δsin, Δcos of the carriage's
    position (`StepData.carriage_mm`: where the cycle acts, after the losses and the play).

    Frequencies are spaced so that neighbours drift a quarter cycle apart over the stroke
    (finer misses nothing, coarser could step over a period), from periods of 1 mm (in the
    axis's `unit`) to the span; with `longest_mm` (the fit's start) also partial cycles up to
    it, spaced finer. At most `max_steps` steps are used (an evenly thinned subset: this is a
    starting point and a screen, the fit uses all). Returns (amplitude, period, phase, F
    statistic of the best period, frequencies tried)."""
    idx = np.flatnonzero(data.moving)
    if idx.size > max_steps:
        idx = idx[np.linspace(0, idx.size - 1, max_steps).astype(np.int64)]
    before, after = data.carriage_mm
    xa, xb, r = after[idx], before[idx], resid[idx]
    span = max(ranges.x_span, 2.0 * ranges.unit)
    freqs = np.arange(1.0 / span, 1.0 / ranges.unit, 0.25 / span)  # cycles per mm
    if longest_mm is not None and longest_mm > span:
        # partial cycles: their amplitude and period trade off, so they are spaced finer
        part = np.arange(1.0 / longest_mm, 1.0 / span - 0.03 / span, 0.0625 / span)
        freqs = np.concatenate([part, freqs])
    best = (0.0, 1.0 / float(freqs[0]), 0.0, 0.0)
    for chunk, f, c0, c1 in harmonic_f(xa, xb, r, freqs):
        k = int(np.argmax(f))
        if f[k] > best[3]:
            # A sin(wx + φ) = A cos φ sin wx + A sin φ cos wx
            best = (
                float(np.hypot(c0[k], c1[k])),
                1.0 / float(chunk[k]),
                float(np.arctan2(c1[k], c0[k])),
                float(f[k]),
            )
    return (*best, int(freqs.size))


def harmonic_f(xa: np.ndarray, xb: np.ndarray, r: np.ndarray, freqs: np.ndarray):
    """Per chunk of frequencies (cycles per mm): the F statistic of `r ≈ c0·Δsin + c1·Δcos`
    of the positions before and after each step, and c0, c1."""
    m, h = 0.5 * (xa + xb), 0.5 * (xa - xb)
    rss0, n = float(r @ r), r.size
    for chunk in np.array_split(freqs, max(1, freqs.size // 32)):
        w = 2.0 * np.pi * chunk[:, None]
        sh = 2.0 * np.sin(w * h)
        a = np.cos(w * m) * sh  # sin(w xa) − sin(w xb)
        b = -np.sin(w * m) * sh  # cos(w xa) − cos(w xb)
        aa, ab, bb = (a * a).sum(1), (a * b).sum(1), (b * b).sum(1)
        ar, br = a @ r, b @ r
        det = aa * bb - ab * ab + 1e-12
        c0 = (bb * ar - ab * br) / det
        c1 = (aa * br - ab * ar) / det
        expl = c0 * ar + c1 * br
        yield chunk, (expl / 2.0) / np.maximum((rss0 - expl) / max(n - 2, 1), 1e-300), c0, c1


def grid_scan(
    resid: np.ndarray,
    data: StepData,
    ranges: DataRanges,
    max_steps: int = 1000,
    n_best: int = 2,
    y_mm: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[dict[str, float]]:
    """Best step grids. On a grid every step the drive makes is a multiple of the pitch, so the
    pitch is the largest one whose comb `mean cos(2π (u + r)/q)` is near the best (`r` the
    current model's residual, so its losses are put back); the phase
    (and a finer pitch) then come from least squares of `r ≈ e(X_i) − e(X_{i−1})`, `e` the
    rounding error of the position `y` the grid acts on (`y_mm` = before, after each step,
    from the current model's per-step effects; default the commanded position)."""
    idx = np.flatnonzero(data.moving)
    if idx.size > max_steps:
        idx = idx[np.linspace(0, idx.size - 1, max_steps).astype(np.int64)]
    d = data.u_mm[idx] + resid[idx]  # the grid's step: the current model's losses put back
    lo, hi = Quantisation.search(ranges)["step_mm"][0], max(ranges.u_hi, 1e-3)
    pitches = np.geomspace(lo, max(hi, 1.01 * lo), int(np.ceil(np.log(hi / lo) / 0.002)) + 2)
    comb = np.concatenate(
        [
            np.cos(2.0 * np.pi * d[None, :] / c[:, None]).mean(1)
            for c in np.array_split(pitches, max(1, pitches.size // 64))
        ]
    )
    peaks = np.flatnonzero((comb[1:-1] >= comb[:-2]) & (comb[1:-1] >= comb[2:])) + 1
    if peaks.size == 0:
        return [{"step_mm": float(pitches[int(np.argmax(comb))]), "phase_mm": 0.0}]
    top = float(comb[peaks].max())
    good = peaks[comb[peaks] >= 0.9 * top]
    order = [float(pitches[int(good.max())])]
    order += [float(pitches[int(k)]) for k in peaks[np.argsort(-comb[peaks])]]
    yb, ya = y_mm if y_mm is not None else (data.x_before_mm, data.x_after_mm)
    xa, xb, r = ya[idx], yb[idx], resid[idx]
    # a grid near the noise floor hides from the comb (its steps blur), not from the rounding
    # error it leaves along the commanded position: the harmonic of that sawtooth at 1/pitch,
    # for pitches down to GRID_SIGMAS noise levels, spaced as the periodogram
    fine = np.arange(1.0 / hi, 1.0 / max(lo, GRID_SIGMAS * ranges.sigma0), 0.25 / ranges.x_span)
    if fine.size:
        fs = [
            (float(f[k]), float(ch[k]))
            for ch, f, _, _ in harmonic_f(xa, xb, r, fine)
            for k in [int(np.argmax(f))]
        ]
        order[1:1] = [1.0 / fr for _, fr in sorted(fs, reverse=True)[:n_best]]
    out: list[dict[str, float]] = []
    for q0 in order:
        if any(abs(o["step_mm"] / q0 - 1.0) < 0.02 for o in out):
            continue
        best = (np.inf, q0, 0.0)
        rel = 0.25 * q0 / ranges.x_span
        for q in q0 * (1.0 + rel * np.arange(-40, 41)):
            ph = q * np.arange(24)[:, None] / 24.0
            pred = (quantise(xa[None, :], q, ph) - xa) - (quantise(xb[None, :], q, ph) - xb)
            rss = ((r[None, :] - pred) ** 2).sum(1)
            j = int(np.argmin(rss))
            if rss[j] < best[0]:
                best = (float(rss[j]), float(q), float(ph[j, 0]))
        out.append({"step_mm": best[1], "phase_mm": best[2]})
        if len(out) >= n_best:
            break
    return out


@dataclass(frozen=True)
class LogProbe:
    """A log and the current model's residual, as a starting point reads them (the plant's
    `Probe`: the analysis's algorithms the effect classes call)."""

    data: StepData
    ranges: DataRanges
    resid: np.ndarray
    u_mm: np.ndarray
    v_mm_s: np.ndarray
    x_before_mm: np.ndarray
    travel_mm: np.ndarray
    moving: np.ndarray
    prev: np.ndarray

    @classmethod
    def of(cls, data: StepData, ranges: DataRanges, resid: np.ndarray) -> LogProbe:
        d = data
        return cls(d, ranges, resid, d.u_mm, d.v_mm_s, d.x_before_mm, d.travel_mm, d.moving, d.prev)

    def least_squares(self, regressor: np.ndarray) -> float:
        m = self.data.moving
        a, r = regressor[m], self.resid[m]
        den = float(a @ a)
        return float(a @ r) / den if den > 0 else 0.0

    def periodogram(self, longest_mm: float | None) -> tuple[float, float, float]:
        amp, per, ph, _, _ = periodogram_start(
            self.resid, self.data, self.ranges, longest_mm=longest_mm
        )
        return amp, per, ph

    def grid_scan(self) -> list[Params]:
        return grid_scan(self.resid, self.data, self.ranges)


def start_grid(name: str, data: StepData, ranges: DataRanges, resid: np.ndarray) -> list[Params]:
    """Starting points for a new effect: its class's starts (a coarse grid over its nonlinear
    parameters, or estimates from the residual), and the effect switched off, so that a
    candidate never fits worse than the model without it."""
    cls = EFFECT_TYPES[name]
    return [*cls.starts(LogProbe.of(data, ranges, resid)), neutral(name, data, ranges)]


def neutral(name: str, data: StepData, ranges: DataRanges) -> Params:
    """Parameters at which the effect does nothing (or, for a grid, nothing measurable)."""
    return EFFECT_TYPES[name].neutral(ranges)
    raise ValueError(name)
