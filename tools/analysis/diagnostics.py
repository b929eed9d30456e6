"""Residual diagnostics: where and how a model disagrees with the data.

Tests are rank-based (Kruskal–Wallis across bins, Ljung–Box on normal scores) so that heavy
tails, which the Student-t noise already describes, are not mistaken for structure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from tools.analysis.data import StepData
from tools.analysis.model import DataRanges, periodogram_start

ALPHA = 0.01  # family-wise level for "structure remains"


@dataclass
class Binned:
    variable: str
    centers: list[float]
    means: list[float]
    ses: list[float]
    counts: list[int]
    p_value: float


def _bins(values: np.ndarray, resid: np.ndarray, name: str, n_bins: int = 8,
          categorical: bool = False) -> Binned:
    if categorical:
        labels = values.astype(int)
    else:
        edges = np.unique(np.quantile(values, np.linspace(0, 1, n_bins + 1)))
        labels = np.clip(np.searchsorted(edges, values, side="right") - 1, 0,
                         max(len(edges) - 2, 0))
    groups = [g for g in (resid[labels == k] for k in np.unique(labels)) if g.size >= 3]
    p = float(stats.kruskal(*groups).pvalue) if len(groups) >= 2 else 1.0
    centers, means, ses, counts = [], [], [], []
    for k in np.unique(labels):
        sel = labels == k
        centers.append(float(np.mean(values[sel])))
        means.append(float(np.mean(resid[sel])))
        ses.append(float(np.std(resid[sel], ddof=1) / np.sqrt(sel.sum())) if sel.sum() > 1
                   else 0.0)
        counts.append(int(sel.sum()))
    return Binned(name, centers, means, ses, counts, p if np.isfinite(p) else 1.0)


def acf_within_runs(z: np.ndarray, data: StepData, max_lag: int) -> np.ndarray:
    """Autocorrelation pooled over runs (pairs never cross a run boundary)."""
    z = z - z.mean()
    denom = float(z @ z) / z.size
    pos = data.layout.pos_in_run
    out = np.zeros(max_lag)
    for k in range(1, max_lag + 1):
        ok = pos >= k
        i = np.flatnonzero(ok)
        out[k - 1] = float(np.mean(z[i] * z[i - k])) / denom if i.size else 0.0
    return out


def ljung_box(z: np.ndarray, data: StepData, max_lag: int = 10,
              n_fitted: int = 0) -> tuple[float, float, np.ndarray]:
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

    def p_values(self) -> dict[str, float]:
        out = {f"kruskal_{b.variable}": b.p_value for b in self.binned}
        out.update({"ljung_box": self.ljung_box_p, "bias": self.bias_p,
                    "periodicity": self.periodic_p})
        return out

    def structure(self) -> list[str]:
        """Diagnostics that still show structure (Bonferroni over all the tests)."""
        ps = self.p_values()
        return [k for k, p in ps.items() if p < ALPHA / len(ps)]


def diagnose(resid: np.ndarray, data: StepData, n_ar: int = 0) -> Diagnostics:
    """Tests on per-step residuals `resid` (innovations for a fitted model)."""
    m = data.moving
    r = resid[m]
    variables = {
        "step_mm": (np.abs(data.u_mm[m]), False),
        "speed_mm_s": (np.abs(data.v_mm_s[m]), False),
        "reversal": (data.reversal[m], True),
        "position_mm": (data.x_before_mm[m], False),
        "step_in_run": (data.layout.pos_in_run[m].astype(float), False),
    }
    binned = [_bins(v, r, k, categorical=c) for k, (v, c) in variables.items()]
    zs = np.zeros(data.n_steps)
    zs[m] = normal_scores(r)
    q, p, rho = ljung_box(zs, data, n_fitted=n_ar)
    bias_p = float(stats.wilcoxon(r).pvalue) if r.size > 10 and np.any(r != 0) else 1.0
    ranges = DataRanges.of(data)
    _, per, _, f, n_freqs = periodogram_start(resid, data, ranges)
    n_used = min(int(m.sum()), 2000)
    periodic_p = float(min(1.0, n_freqs * stats.f.sf(f, 2, max(n_used - 2, 1))))
    sd = float(np.std(r, ddof=1)) if r.size > 1 else 0.0
    shape = {"mean_mm": float(np.mean(r)), "std_mm": sd,
             "skew": float(stats.skew(r)) if r.size > 2 else 0.0,
             "excess_kurtosis": float(stats.kurtosis(r)) if r.size > 3 else 0.0,
             "mae_over_rmse": float(np.mean(np.abs(r)) / np.sqrt(np.mean(r**2)))
             if r.size else 0.0}
    return Diagnostics(binned, q, p, rho.tolist(), bias_p, periodic_p, per, shape)
