"""Residual diagnostics: where and how a model disagrees with the data.

Location and spread, against every variable of the log: the step's size, speed and direction,
reversals, position, the previous step's size (in the current direction), speed and direction,
time within the run, time across the session (step index) and run order, and any other
numeric column the log holds. Tests are rank-based (Kruskal–Wallis on the residual aligned
with the step's direction for location, Fligner–Killeen for spread, Ljung–Box on normal
scores) so that heavy tails, which the Student-t noise already describes, are not mistaken for
structure. All of them, with the bias and periodicity tests, share one family-wise level
(Bonferroni).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from tools.analysis.data import StepData
from tools.analysis.model import DataRanges, periodogram_start

ALPHA = 0.01  # family-wise level for "structure remains"
N_BINS = 8
TAIL_SIGMAS = 4.0  # an aligned residual beyond this many robust sds is a tail event
#: continuous variables a fine deterministic pattern is looked for along (sorted neighbours)
PATTERN_VARIABLES = (
    "step_mm",
    "speed_mm_s",
    "position_mm",
    "prev_step_mm",
    "prev_speed_mm_s",
    "time_in_run_s",
)
#: diagnostic kinds that test the mean (location) rather than the noise
LOCATION_KINDS = ("kruskal", "pattern", "bias", "periodicity", "tails")


@dataclass
class Binned:
    variable: str
    centers: list[float]
    means: list[float]
    ses: list[float]
    counts: list[int]
    p_value: float  # location (Kruskal–Wallis)
    spreads: list[float]  # robust spread (1.4826 MAD) per bin
    spread_p: float  # spread (Fligner–Killeen)


def bin_labels(values: np.ndarray, n_bins: int = N_BINS, categorical: bool = False) -> np.ndarray:
    if categorical:
        return np.unique(values, return_inverse=True)[1].ravel()
    edges = np.unique(np.quantile(values, np.linspace(0, 1, n_bins + 1)))
    return np.clip(np.searchsorted(edges, values, side="right") - 1, 0, max(len(edges) - 2, 0))


def _p(test, groups: list[np.ndarray]) -> float:
    if len(groups) < 2:
        return 1.0
    try:
        p = float(test(*groups).pvalue)
    except ValueError:  # all values identical
        return 1.0
    return p if np.isfinite(p) else 1.0


def _bins(
    values: np.ndarray, aligned: np.ndarray, resid: np.ndarray, name: str, categorical: bool = False
) -> Binned:
    labels = bin_labels(values, categorical=categorical)
    ks = [k for k in np.unique(labels) if (labels == k).sum() >= 3]
    p_loc = _p(stats.kruskal, [aligned[labels == k] for k in ks])
    p_spread = _p(stats.fligner, [resid[labels == k] for k in ks])
    centers, means, ses, counts, spreads = [], [], [], [], []
    for k in np.unique(labels):
        sel = labels == k
        n = int(sel.sum())
        centers.append(float(np.mean(values[sel])))
        means.append(float(np.mean(aligned[sel])))
        ses.append(float(np.std(aligned[sel], ddof=1) / np.sqrt(n)) if n > 1 else 0.0)
        counts.append(n)
        r = resid[sel]
        spreads.append(1.4826 * float(np.median(np.abs(r - np.median(r)))))
    return Binned(name, centers, means, ses, counts, p_loc, spreads, p_spread)


def acf_within_runs(z: np.ndarray, data: StepData, max_lag: int) -> np.ndarray:
    """Autocorrelation pooled over runs (pairs never cross a run boundary)."""
    z = z - z.mean()
    denom = float(z @ z) / z.size
    pos = data.layout.pos_in_run
    out = np.zeros(max_lag)
    for k in range(1, max_lag + 1):
        i = np.flatnonzero(pos >= k)
        out[k - 1] = float(np.mean(z[i] * z[i - k])) / denom if i.size else 0.0
    return out


def ljung_box(
    z: np.ndarray, data: StepData, max_lag: int = 10, n_fitted: int = 0
) -> tuple[float, float, np.ndarray]:
    """Ljung–Box Q on within-run autocorrelations of normal scores; (Q, p, acf)."""
    lag = int(max(1, min(max_lag, int(data.layout.length.min()) - 1)))
    rho = acf_within_runs(z, data, lag)
    pos = data.layout.pos_in_run
    n_pairs = np.array([(pos >= k).sum() for k in range(1, lag + 1)], dtype=float)
    # Ljung–Box with each lag's own pair count (pairs pooled over runs)
    q = float(np.sum(rho**2 * (n_pairs + 2.0)))
    p = float(stats.chi2.sf(q, max(lag - n_fitted, 1)))
    return q, p, rho


def normal_scores(x: np.ndarray) -> np.ndarray:
    r = stats.rankdata(x)
    return stats.norm.ppf((r - 0.5) / x.size)


#: what each diagnostic key means, for the report and for naming unexplained structure
DIAGNOSTIC_KINDS = {"kruskal": "location (Kruskal–Wallis)", "spread": "spread (Fligner–Killeen)"}


@dataclass
class Diagnostics:
    binned: list[Binned]
    ljung_box_q: float
    ljung_box_p: float
    acf: list[float]
    bias_p: float
    periodic_p: float
    period_mm: float
    shape: dict[str, float]
    pattern_p: dict[str, float] = field(default_factory=dict)  # per variable
    tails_p: float = 1.0

    def p_values(self) -> dict[str, float]:
        out = {f"kruskal_{b.variable}": b.p_value for b in self.binned}
        out.update({f"spread_{b.variable}": b.spread_p for b in self.binned})
        out.update({f"pattern_{k}": p for k, p in self.pattern_p.items()})
        out.update(
            {
                "ljung_box": self.ljung_box_p,
                "bias": self.bias_p,
                "periodicity": self.periodic_p,
                "tails": self.tails_p,
            }
        )
        return out

    def location(self) -> list[str]:
        """The significant diagnostics that say the mean is wrong (not the noise's shape)."""
        return [k for k in self.structure() if k.split("_")[0] in LOCATION_KINDS]

    @property
    def threshold(self) -> float:
        return ALPHA / len(self.p_values())

    def structure(self) -> list[str]:
        """Diagnostics that still show structure (Bonferroni over all the tests)."""
        ps = self.p_values()
        return sorted((k for k, p in ps.items() if p < self.threshold), key=ps.__getitem__)

    def strongest(self) -> tuple[str, float]:
        ps = self.p_values()
        k = min(ps, key=ps.__getitem__)
        return k, ps[k]


def variables(data: StepData) -> dict[str, tuple[np.ndarray, bool, np.ndarray]]:
    """Each diagnostic variable: (values per step, categorical, steps where it is defined)."""
    m = data.moving
    p = data.prev
    has_prev = m & (p >= 0)
    pi = np.maximum(p, 0)
    s = np.sign(data.u_mm)
    out = {
        "step_mm": (np.abs(data.u_mm), False, m),
        "speed_mm_s": (np.abs(data.v_mm_s), False, m),
        "direction": (s, True, m),
        "reversal": (data.reversal.astype(float), True, m),
        "position_mm": (data.x_before_mm, False, m),
        "step_in_run": (data.layout.pos_in_run.astype(float), False, m),
        "time_in_run_s": (data.t_s, False, m & np.isfinite(data.t_s)),
        "prev_step_mm": (data.u_mm[pi] * s, False, has_prev),  # + : same direction
        "prev_speed_mm_s": (np.abs(data.v_mm_s[pi]), False, has_prev),
        "prev_direction": (s[pi] * s, True, has_prev),
        "session_step": (np.arange(data.n_steps, dtype=float), False, m),
        "run_order": (data.layout.run_of.astype(float), data.n_runs <= N_BINS, m),
    }
    for k, x in data.extras.items():
        out[f"log_{k}"] = (x, np.unique(x[np.isfinite(x)]).size <= 3, m & np.isfinite(x))
    return out


def neighbour_pattern(values: np.ndarray, aligned: np.ndarray) -> float:
    """p of a deterministic pattern along a variable, however fine (a sawtooth): the lag-1
    correlation of the aligned residual's normal scores in the variable's order (iid: about
    N(0, 1/n); one-sided, a pattern makes neighbours alike)."""
    if aligned.size < 30:
        return 1.0
    z = normal_scores(aligned)[np.argsort(values, kind="stable")]
    rho = float(np.mean(z[1:] * z[:-1]) / np.mean(z * z))
    return float(stats.norm.sf(rho * np.sqrt(z.size)))


def tail_balance(aligned: np.ndarray) -> float:
    """p of one-sided tail events (rare large losses, a mixture: missed steps): under noise
    symmetric about the model, the residuals beyond TAIL_SIGMAS robust sds fall on either
    side alike (two-sided binomial)."""
    s = 1.4826 * float(np.median(np.abs(aligned - np.median(aligned))))
    if s <= 0:
        return 1.0
    lo, hi = int((aligned < -TAIL_SIGMAS * s).sum()), int((aligned > TAIL_SIGMAS * s).sum())
    if lo + hi == 0:
        return 1.0
    return float(stats.binomtest(lo, lo + hi, 0.5).pvalue)


def _tested(data: StepData) -> list[tuple[str, np.ndarray, bool, np.ndarray, bool]]:
    """The variables the binned tests run on: (name, values, categorical, defined, with a fine
    pattern test)."""
    out = []
    for k, (v, cat, ok) in variables(data).items():
        if ok.sum() < 20 or np.unique(v[ok]).size < 2:
            continue
        out.append((k, v, cat, ok, k in PATTERN_VARIABLES or (k.startswith("log_") and not cat)))
    return out


def _standardised(resid: np.ndarray, data: StepData, scale: np.ndarray | None) -> np.ndarray:
    if scale is None:
        return resid
    return resid / np.where(scale > 0, scale, 1.0) * float(np.median(scale[data.moving]))


def _within_run_scores(resid: np.ndarray, data: StepData) -> np.ndarray:
    zs = np.zeros(data.n_steps)
    zs[data.moving] = normal_scores(resid[data.moving])
    return zs


def _level(data: StepData) -> float:
    """The family-wise level of one of `diagnose`'s tests (Bonferroni over all of them)."""
    tested = _tested(data)
    n_tests = 2 * len(tested) + sum(t[4] for t in tested) + 4  # + Ljung–Box, bias, period, tails
    return ALPHA / n_tests


def _periodicity(resid: np.ndarray, data: StepData) -> tuple[float, float]:
    """(p, period_mm) of the best whole-cycle period (Bonferroni over the periods tried)."""
    _, per, _, f, n_freqs = periodogram_start(resid, data, DataRanges.of(data))
    n_used = min(int(data.moving.sum()), 2000)
    return float(min(1.0, n_freqs * stats.f.sf(f, 2, max(n_used - 2, 1)))), per


def autocorrelation_flagged(
    resid: np.ndarray, data: StepData, n_ar: int = 0, scale: np.ndarray | None = None
) -> bool:
    """Whether `diagnose` would find the Ljung–Box test significant at its family-wise level,
    without running the other tests."""
    zs = _within_run_scores(_standardised(resid, data, scale), data)
    return ljung_box(zs, data, n_fitted=n_ar)[1] < _level(data)


def periodicity_flagged(resid: np.ndarray, data: StepData, scale: np.ndarray | None = None) -> bool:
    """Whether `diagnose` would find the periodicity test significant at its family-wise
    level, without running the other tests."""
    return _periodicity(_standardised(resid, data, scale), data)[0] < _level(data)


def diagnose(
    resid: np.ndarray, data: StepData, n_ar: int = 0, scale: np.ndarray | None = None
) -> Diagnostics:
    """Tests on per-step residuals `resid` (innovations for a fitted model). With `scale` (the
    model's noise scale per step, when it has a spread model) the tests see standardised
    residuals, so a spread the model describes is not reported as structure."""
    m = data.moving
    resid = _standardised(resid, data, scale)
    aligned = resid * np.sign(data.u_mm)
    binned = []
    pattern = {}
    for k, v, cat, ok, fine in _tested(data):
        binned.append(_bins(v[ok], aligned[ok], resid[ok], k, categorical=cat))
        if fine:
            pattern[k] = neighbour_pattern(v[ok], aligned[ok])
    r = resid[m]
    zs = _within_run_scores(resid, data)
    q, p, rho = ljung_box(zs, data, n_fitted=n_ar)
    bias_p = float(stats.wilcoxon(r).pvalue) if r.size > 10 and np.any(r != 0) else 1.0
    periodic_p, per = _periodicity(resid, data)
    sd = float(np.std(r, ddof=1)) if r.size > 1 else 0.0
    shape = {
        "mean_mm": float(np.mean(r)),
        "std_mm": sd,
        "skew": float(stats.skew(r)) if r.size > 2 else 0.0,
        "excess_kurtosis": float(stats.kurtosis(r)) if r.size > 3 else 0.0,
        "mae_over_rmse": float(np.mean(np.abs(r)) / np.sqrt(np.mean(r**2))) if r.size else 0.0,
    }
    return Diagnostics(
        binned,
        q,
        p,
        rho.tolist(),
        bias_p,
        periodic_p,
        per,
        shape,
        pattern,
        tail_balance(aligned[m]),
    )
