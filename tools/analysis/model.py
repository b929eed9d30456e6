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

from dataclasses import dataclass
from functools import cached_property
from types import SimpleNamespace

import numpy as np
from scipy.special import gammaln

from firmware_shims.world.plant import (
    EFFECT_ORDER,
    NOISE_EFFECTS,
    PlantSpec,
    deterministic_responses,
    make_effect,
)
from firmware_shims.world.plant.vector import quantise
from tools.analysis.data import StepData

DF_BOUNDS = (2.05, 300.0)
#: fraction of the gap a chain's first move loses, integrated over (uniform prior)
PLAY_NODES = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)
#: parameters whose lower bound 0 means "this part of the effect is absent" (not a bound hit)
#: (an effect whose strength sits there is absent, never "at a bound")
NATURAL_ZERO = {
    ("spread", "step_ratio"),
    ("spread", "speed_s"),
    ("stiction", "loss_mm"),
    ("backlash", "gap_mm"),
    ("depth_friction", "loss_mm_per_mm"),
    ("step_saturation", "slope"),
    ("velocity_lag", "slope_s"),
    ("carry_over", "fraction"),
    ("quantisation", "step_mm"),  # the drive's own step: a grid no coarser than the drive
}
#: the finest step grid searched: one step of the drive (AZD-KD, 0.006 mm per step)
DRIVE_STEP_MM = 0.006
#: an entry point of depth friction is searched this many spans before the first position
ENTRY_BEFORE_SPANS = 2.0
#: the finest grid looked for by its rounding sawtooth, in noise levels (finer is noise)
GRID_SIGMAS = 1.5
#: a cyclic lead error's period is searched up to this many times the observed span of
#: positions: a partial cycle over the stroke is identifiable from its curvature (a lead error
#: growing along the stroke); beyond, it is a polynomial the span cannot tell from a longer one
PERIOD_SPAN_FACTOR = 4.0
#: the plant file's largest period (`Periodic.period_mm`)
PERIOD_MAX_MM = 1000.0


@dataclass(frozen=True)
class ParamDef:
    effect: str
    name: str
    lo: float
    hi: float
    scale: float


@dataclass(frozen=True)
class DataRanges:
    """Observed ranges that bound knees, periods, grids (outside them, unidentifiable)."""

    u_lo: float
    u_hi: float
    v_lo: float
    v_hi: float
    x_lo: float
    x_hi: float
    travel_m: float
    sigma0: float

    @property
    def x_span(self) -> float:
        return max(self.x_hi - self.x_lo, 1.0)

    @property
    def period_hi_mm(self) -> float:
        """The longest period searched for a cyclic lead error."""
        return min(PERIOD_SPAN_FACTOR * self.x_span, PERIOD_MAX_MM)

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
        )


def param_defs(name: str, rng: DataRanges) -> list[ParamDef]:
    u_hi, v_hi = max(rng.u_hi, 1e-3), max(rng.v_hi, 1e-3)
    s0 = rng.sigma0
    table: dict[str, list[tuple[str, float, float, float]]] = {
        "scale": [("ratio", -0.5, 0.5, 0.01)],
        "drift": [("ratio_per_m", -0.5 / rng.travel_m, 0.5 / rng.travel_m, 0.01 / rng.travel_m)],
        "stiction": [("loss_mm", 0.0, u_hi, max(0.02, 0.05 * u_hi))],
        "depth_friction": [
            # the catheter may already be inside when the log begins: entry before the data
            (
                "entry_mm",
                rng.x_lo - ENTRY_BEFORE_SPANS * rng.x_span,
                rng.x_hi,
                max(0.5, 0.02 * rng.x_span),
            ),
            ("loss_mm_per_mm", 0.0, u_hi / rng.x_span, 0.05 * u_hi / rng.x_span),
        ],
        "step_saturation": [
            ("knee_mm", rng.u_lo, rng.u_hi, max(0.1, 0.1 * u_hi)),
            ("slope", 0.0, 1.0, 0.05),
        ],
        "velocity_lag": [
            ("knee_mm_s", rng.v_lo, rng.v_hi, max(0.5, 0.1 * v_hi)),
            ("slope_s", 0.0, 2.0 * u_hi / v_hi, 0.2 * u_hi / v_hi / 10),
        ],
        "quantisation": [
            ("step_mm", DRIVE_STEP_MM, u_hi, 0.01),
            ("phase_mm", -1e3, 1e3, 0.01),
        ],
        "backlash": [("gap_mm", 0.0, 2.0 * u_hi, max(0.02, 0.05 * u_hi))],
        "periodic": [
            ("amplitude_mm", -2.0 * u_hi, 2.0 * u_hi, max(0.01, 0.02 * u_hi)),
            ("period_mm", 0.5, max(1.0, rng.period_hi_mm), 0.5),
            ("phase_rad", -4.0 * np.pi, 4.0 * np.pi, 0.3),
        ],
        "carry_over": [("fraction", 0.0, 0.9, 0.02)],
        "ar1": [("phi", -0.95, 0.95, 0.05)],
        "spread": [
            (
                "step_ratio",
                0.0,
                min(1.0, 20.0 * s0 / max(rng.u_lo, 1e-3)),
                max(1e-4, 0.1 * s0 / u_hi),
            ),
            ("speed_s", 0.0, min(1.0, 20.0 * s0 / max(rng.v_lo, 1e-3)), max(1e-5, 0.1 * s0 / v_hi)),
        ],
    }
    return [ParamDef(name, n, lo, hi, s) for n, lo, hi, s in table[name]]


def student_t_nll(eta: np.ndarray, sigma: np.ndarray | float, df: float) -> np.ndarray:
    c = gammaln(0.5 * (df + 1.0)) - gammaln(0.5 * df) - 0.5 * np.log(df * np.pi)
    return 0.5 * (df + 1.0) * np.log1p((eta / sigma) ** 2 / df) - c + np.log(sigma)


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


def nll_terms(
    effects: list, sigma_mm: float, df: float | None, data: StepData, gaussian: bool = False
) -> Terms:
    """The likelihood of a plant (typed or fast effects) on the whole log."""
    by = {e.name: e for e in effects}
    physics = [e for e in effects if e.name not in NOISE_EFFECTS]
    lost = PLAY_NODES if "backlash" in by and by["backlash"].gap_mm > 0 else (0.0,)
    dets = deterministic_responses(
        data.u_mm, data.v_mm_s, data.start_mm, physics, data.layout, data.carried, lost
    )
    phi = float(by["ar1"].phi) if "ar1" in by else 0.0
    prev = data.prev

    def innov(det: np.ndarray) -> np.ndarray:
        r = data.d_mm - det
        if phi:
            r = r - phi * np.where(prev >= 0, r[np.maximum(prev, 0)], 0.0)
        return r

    sig: np.ndarray | float = max(sigma_mm, 1e-12)  # a scalar unless the noise has a spread
    if "spread" in by:
        sp = by["spread"]
        sig = np.maximum(
            sig + sp.step_ratio * np.abs(data.u_mm) + sp.speed_s * np.abs(data.v_mm_s), 1e-12
        )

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

    def fast_effects(self, x: np.ndarray) -> list[SimpleNamespace]:
        """Attribute bags for the plant's vector functions (no validation: inner loop)."""
        parts = self.split(x)
        return [SimpleNamespace(name=n, **parts[n]) for n in self.names]

    def plant(self, x: np.ndarray, description: str = "") -> PlantSpec:
        parts = self.split(x)
        effects: list = [make_effect(n, **parts[n]) for n in self.names]
        return PlantSpec(
            sigma_mm=float(np.exp(parts["noise"]["log_sigma"])),
            noise_df=float(np.exp(parts["noise"]["log_df"])),
            effects=effects,
            description=description,
        )

    def terms(self, x: np.ndarray, data: StepData) -> Terms:
        noise = self.split(x)["noise"]
        return nll_terms(
            self.fast_effects(x),
            float(np.exp(noise["log_sigma"])),
            float(np.exp(noise["log_df"])),
            data,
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
        a fraction of a wide range. A strength at its physical zero (`NATURAL_ZERO`) means the
        effect is absent, not a bound hit; phases are circular and never at a bound. Without
        `data` only an estimate exactly at a bound is reported."""
        out = []
        f0: float | None = None
        for i, p in enumerate(self.defs):
            if p.effect == "noise" or p.name in ("phase_rad", "phase_mm"):
                continue
            if names is not None and p.effect not in names:
                continue
            v = float(x[i])
            cands = [(p.hi, v - p.hi)]
            if (p.effect, p.name) not in NATURAL_ZERO:
                cands.append((p.lo, v - p.lo))
            b, dist = min(cands, key=lambda c: abs(c[1]))
            d = abs(dist)
            if d <= 1e-9 * max(p.scale, 1e-12):
                out.append((p.effect, p.name, v, b))
                continue
            if p.effect == "quantisation":  # piecewise constant: no curvature to read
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
    """Best period for a cyclic lead error by least squares on Δsin, Δcos of the position.

    Frequencies are spaced so that neighbours drift a quarter cycle apart over the stroke
    (finer misses nothing, coarser could step over a period), from periods of 1 mm to the
    span; with `longest_mm` (the fit's start) also partial cycles up to it, spaced finer. At
    most `max_steps` steps are used (an evenly thinned subset: this is a starting point and a
    screen, the fit uses all). Returns (amplitude, period, phase, F statistic of the best
    period, frequencies tried)."""
    idx = np.flatnonzero(data.moving)
    if idx.size > max_steps:
        idx = idx[np.linspace(0, idx.size - 1, max_steps).astype(np.int64)]
    xa, xb, r = data.x_after_mm[idx], data.x_before_mm[idx], resid[idx]
    span = max(ranges.x_span, 2.0)
    freqs = np.arange(1.0 / span, 1.0, 0.25 / span)  # cycles per mm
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
    lo, hi = param_defs("quantisation", ranges)[0].lo, max(ranges.u_hi, 1e-3)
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


def _ls(a: np.ndarray, r: np.ndarray) -> float:
    den = float(a @ a)
    return float(a @ r) / den if den > 0 else 0.0


def start_grid(
    name: str, data: StepData, ranges: DataRanges, resid: np.ndarray, current: list | None = None
) -> list[dict[str, float]]:
    """Starting points for a new effect: a coarse grid over its nonlinear parameters
    (`current`: the current model's effects, where a start depends on them), and the effect
    switched off, so that a candidate never fits worse than the model without it."""
    return [*_start_grid(name, data, ranges, resid, current), neutral(name, data, ranges)]


def neutral(name: str, data: StepData, ranges: DataRanges) -> dict[str, float]:
    """Parameters at which the effect does nothing (or, for a grid, nothing measurable)."""
    table = {
        "scale": {"ratio": 0.0},
        "drift": {"ratio_per_m": 0.0},
        "stiction": {"loss_mm": 0.0},
        "depth_friction": {"entry_mm": 0.5 * (ranges.x_lo + ranges.x_hi), "loss_mm_per_mm": 0.0},
        "step_saturation": {"knee_mm": ranges.u_hi, "slope": 0.0},
        "velocity_lag": {"knee_mm_s": ranges.v_hi, "slope_s": 0.0},
        "quantisation": {"step_mm": param_defs(name, ranges)[0].lo, "phase_mm": 0.0},
        "backlash": {"gap_mm": 0.0},
        "periodic": {"amplitude_mm": 0.0, "period_mm": min(10.0, ranges.x_span), "phase_rad": 0.0},
        "carry_over": {"fraction": 0.0},
        "ar1": {"phi": 0.0},
        "spread": {"step_ratio": 0.0, "speed_s": 0.0},
    }
    return table[name]


def _start_grid(
    name: str, data: StepData, ranges: DataRanges, resid: np.ndarray, current: list | None
) -> list[dict[str, float]]:
    m = data.moving
    au = np.abs(data.u_mm[m])
    av = np.abs(data.v_mm_s[m])
    s = np.sign(data.u_mm)
    if name == "scale":
        return [{"ratio": r} for r in (-0.05, 0.0, 0.05)]
    if name == "drift":
        a = (data.u_mm * data.travel_mm * 1e-3)[m]
        b = _ls(a, resid[m])
        return [{"ratio_per_m": b}, {"ratio_per_m": 0.0}]
    if name == "stiction":
        return [{"loss_mm": x} for x in (0.01, 0.05, 0.2, 0.5) if x < ranges.u_hi]
    if name == "depth_friction":
        out = []
        for q in (-1.5, -0.6, -0.2, 0.02, 0.2, 0.4, 0.6, 0.8):  # entries before the data too
            e = ranges.x_lo + q * ranges.x_span
            a = (-s * np.maximum(0.0, data.x_before_mm - e))[m]
            out.append({"entry_mm": e, "loss_mm_per_mm": max(0.0, _ls(a, resid[m]))})
        return out
    if name == "backlash":
        return [{"gap_mm": g * max(ranges.u_hi, 1e-3)} for g in (0.01, 0.03, 0.08, 0.2, 0.5)]
    if name == "step_saturation":
        return [
            {"knee_mm": float(np.quantile(au, q)), "slope": sl}
            for q in (0.1, 0.3, 0.5, 0.7, 0.9)
            for sl in (0.05, 0.2, 0.5)
        ]
    if name == "velocity_lag":
        return [
            {"knee_mm_s": float(np.quantile(av, q)), "slope_s": sl * ranges.u_hi / ranges.v_hi}
            for q in (0.1, 0.3, 0.5, 0.7, 0.9)
            for sl in (0.02, 0.1, 0.3)
        ]
    if name == "quantisation":
        return grid_scan(resid, data, ranges)
    if name == "periodic":
        # the best cycle within the span and the best partial cycle over it: the fit keeps
        # whichever start has the higher likelihood
        out = []
        for longest in (None, ranges.period_hi_mm):
            amp, per, ph, _, _ = periodogram_start(resid, data, ranges, longest_mm=longest)
            out.append({"amplitude_mm": amp, "period_mm": per, "phase_rad": ph})
        return out
    if name == "carry_over":
        p = data.prev
        up = np.where(p >= 0, data.u_mm[np.maximum(p, 0)], 0.0)
        c = _ls((up - data.u_mm)[m], resid[m])
        return [{"fraction": float(np.clip(c, 0.0, 0.8))}, {"fraction": 0.05}]
    if name == "ar1":
        prev = data.prev
        ok = prev >= 0
        rho = float(np.corrcoef(resid[ok], resid[prev[ok]])[0, 1]) if ok.sum() > 3 else 0.0
        return [{"phi": float(np.clip(rho, -0.9, 0.9))}, {"phi": 0.0}]
    if name == "spread":
        s0 = ranges.sigma0
        return [
            {
                "step_ratio": a * s0 / max(ranges.u_hi, 1e-3),
                "speed_s": b * s0 / max(ranges.v_hi, 1e-3),
            }
            for a, b in ((0.5, 0.0), (0.0, 0.5), (2.0, 0.0), (0.0, 2.0), (1.0, 1.0))
        ]
    raise ValueError(name)
