"""OUT.json, the markdown report and its PNG plots for one `rcs analyze` run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tools.analysis.core import AnalysisResult
from tools.analysis.diagnostics import Binned
from tools.analysis.schema import AnalysisOut


def to_out(res: AnalysisResult, steplog: str, plant_file: str | None,
           settings: dict[str, Any]) -> AnalysisOut:
    return AnalysisOut(
        steplog=steplog, n_steps=res.data.n_steps, n_runs=res.data.n_runs,
        effects=res.effects, noise=res.noise, baseline=res.baseline, extended=res.extended,
        gain=res.gain, unexplained=res.unexplained, unexplained_by=res.unexplained_by,
        diagnostics_baseline=res.diag_baseline.p_values(),
        diagnostics_extended=res.diag_extended.p_values(),
        selection=res.selection.trace, plant_file=plant_file, settings=settings)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _binned_plot(ax: Any, b: Binned, label: str, color: str) -> None:
    ax.errorbar(b.centers, b.means, yerr=1.96 * np.asarray(b.ses), fmt="o-", ms=3,
                color=color, label=f"{label} (p={b.p_value:.2g})", capsize=2)


def plot_residuals(res: AnalysisResult, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.5))
    for ax, bb, be in zip(axes.ravel(), res.diag_baseline.binned, res.diag_extended.binned,
                          strict=False):
        _binned_plot(ax, bb, "baseline", "tab:red")
        _binned_plot(ax, be, "extended", "tab:blue")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_xlabel(bb.variable)
        ax.set_ylabel("mean residual d − pred (mm)")
        ax.legend(fontsize=7)
    # last panel: residual against position modulo the best candidate period
    ax = axes.ravel()[-1]
    d = res.data
    m = d.moving
    per = res.diag_baseline.period_mm
    phase = (d.x_before_mm[m] % per) / per
    ax.plot(phase, res.baseline_resid[m], ".", ms=1.5, color="tab:red", alpha=0.4,
            label="baseline")
    ax.plot(phase, res.extended_resid[m], ".", ms=1.5, color="tab:blue", alpha=0.4,
            label="extended")
    ax.set_xlabel(f"position modulo {per:.3g} mm (fraction)")
    ax.legend(fontsize=7)
    fig.suptitle("Residuals binned by each variable (95 % bars); Kruskal–Wallis p")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_noise(res: AnalysisResult, path: Path) -> None:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    lags = np.arange(1, len(res.diag_baseline.acf) + 1)
    n = max(res.data.n_steps, 1)
    a1.bar(lags - 0.2, res.diag_baseline.acf, 0.4, color="tab:red",
           label=f"baseline (Ljung–Box p={res.diag_baseline.ljung_box_p:.2g})")
    a1.bar(lags + 0.2, res.diag_extended.acf, 0.4, color="tab:blue",
           label=f"extended (Ljung–Box p={res.diag_extended.ljung_box_p:.2g})")
    a1.axhline(1.96 / np.sqrt(n), color="k", ls=":", lw=0.8)
    a1.axhline(-1.96 / np.sqrt(n), color="k", ls=":", lw=0.8)
    a1.set_xlabel("lag (steps, within runs)")
    a1.set_ylabel("autocorrelation of residual normal scores")
    a1.legend(fontsize=8)
    meas = np.concatenate(res.held_base.meas_err)
    sb = np.concatenate(res.held_base.sim_err)
    se = np.concatenate(res.held_ext.sim_err)
    lo, hi = np.percentile(np.concatenate([meas, sb, se]), [0.5, 99.5])
    bins = np.linspace(lo, hi, 60)
    a2.hist(meas, bins, density=True, color="0.6", label="measured d − u (held out)")
    a2.hist(sb, bins, density=True, histtype="step", color="tab:red", lw=1.5,
            label=f"baseline simulated (W1={res.baseline.wasserstein_mm:.3g} mm)")
    a2.hist(se, bins, density=True, histtype="step", color="tab:blue", lw=1.5,
            label=f"extended simulated (W1={res.extended.wasserstein_mm:.3g} mm)")
    a2.set_xlabel("per-step error d − u (mm)")
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_trajectories(res: AnalysisResult, path: Path, n: int = 3) -> None:
    """Master vs measured vs simulated slave position, as in the paper's Figures 5 and 7."""
    plt = _plt()
    d = res.data
    runs = np.argsort(-d.layout.length, kind="stable")[:n]
    fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs), 3.8), squeeze=False)
    for ax, r in zip(axes[0], runs, strict=True):
        a, ln = int(d.layout.first[r]), int(d.layout.length[r])
        sl = slice(a, a + ln)
        k = np.arange(ln + 1)
        s0 = d.start_mm[r]
        master = np.concatenate([[s0], d.x_after_mm[sl]])
        meas = np.concatenate([[s0], s0 + np.cumsum(d.d_mm[sl])])
        ax.plot(k, master, "k-", lw=1, label="master (commanded X)")
        ax.plot(k, meas, "o", ms=3, color="0.4", label="slave measured")
        ax.plot(k, np.concatenate([[s0], res.held_base.traj[int(r)]]), "--", color="tab:red",
                label="baseline simulated")
        ax.plot(k, np.concatenate([[s0], res.held_ext.traj[int(r)]]), "-", color="tab:blue",
                label="extended simulated")
        ax.set_xlabel("step")
        ax.set_ylabel("position (mm)")
        ax.set_title(f"run {int(d.run_id[a])} (held out)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def markdown(res: AnalysisResult, out: AnalysisOut) -> str:
    lines = [f"# rcs analyze: {out.steplog}", "",
             f"{out.n_runs} runs, {out.n_steps} steps. Baseline: {res.baseline_desc}.", "",
             "## 1. What the baseline gets wrong", "",
             "| diagnostic | baseline p | extended p |", "|---|---|---|"]
    for k, pb in out.diagnostics_baseline.items():
        lines.append(f"| {k} | {pb:.3g} | {out.diagnostics_extended[k]:.3g} |")
    sb, se = res.diag_baseline.shape, res.diag_extended.shape
    lines += ["", "Residual shape (baseline → extended): "
              + ", ".join(f"{k} {sb[k]:.3g} → {se[k]:.3g}" for k in sb)
              + ". A Gaussian has skew 0, excess kurtosis 0, MAE/RMSE 0.80.", "",
              "![residuals](residuals.png)", "", "![noise](noise.png)", "",
              "## 2. The cause: effects found (held-out selection, 95 % bootstrap intervals)", ""]
    if not out.effects:
        lines.append("No effect improves the prediction of held-out runs significantly: "
                     "the baseline is not rejected.")
    for e in out.effects:
        ps = ", ".join(f"`{k}` = {_fmt(v)} [{_fmt(e.ci95[k][0])}, {_fmt(e.ci95[k][1])}]"
                       for k, v in e.params.items())
        lines.append(f"- **{e.name}**: {ps}")
    df = "Gaussian" if out.noise.df is None else f"Student-t, df {out.noise.df:.3g}"
    lines += ["", f"Noise: sigma {out.noise.sigma_mm:.4g} mm ({df}).", "",
              "Selection trace (gain = held-out log-likelihood gain over the current model, "
              "z = paired over runs; candidates far behind the best in-sample are screened):",
              "", "| step | from | candidate | in-sample gain | held-out gain | z |",
              "|---|---|---|---|---|---|"]
    for t in out.selection:
        if t["step"] == "forward":
            for c in t["candidates"]:
                mark = " **added**" if t.get("added") == c["effect"] else ""
                lines.append(f"| forward | {'+'.join(t['from']) or '—'} | {c['effect']}{mark} "
                             f"| {c['insample_gain_nats']} | {c['heldout_gain_nats']} "
                             f"| {c['z']} |")
        else:
            mark = " (dropped)" if t.get("dropped") else ""
            lines.append(f"| backward | — | {t['effect']}{mark} | — | {t['keep_gain_nats']} "
                         f"| {t['z']} |")
    lines += ["", "## 3. Extended plant", "", f"Written to `{out.plant_file}`.", "",
              "## 4. Gain on held-out runs", "",
              "| metric | baseline | extended |", "|---|---|---|"]
    for k in ("rmse_mm", "mae_mm", "nll_per_step", "wasserstein_mm", "ks", "end_error_rmse_mm"):
        lines.append(f"| {k} | {_fmt(getattr(out.baseline, k))} | "
                     f"{_fmt(getattr(out.extended, k))} |")
    lines += ["", "![trajectories](trajectories.png)", "", "## 5. Still unexplained", ""]
    if out.unexplained:
        lines.append("Structure remains after the extension, shown by: "
                     + ", ".join(f"`{k}` (p={out.diagnostics_extended[k]:.2g})"
                                 for k in out.unexplained_by)
                     + ". No candidate effect explains it; none is invented.")
    else:
        lines.append("No diagnostic shows remaining structure (Bonferroni over all tests at "
                     "1 %): the residuals are consistent with independent noise.")
    return "\n".join(lines) + "\n"


def write_report(res: AnalysisResult, out: AnalysisOut, report_dir: Path,
                 plots: bool = True) -> None:
    report_dir.mkdir(parents=True, exist_ok=True)
    if plots:
        plot_residuals(res, report_dir / "residuals.png")
        plot_noise(res, report_dir / "noise.png")
        plot_trajectories(res, report_dir / "trajectories.png")
    (report_dir / "report.md").write_text(markdown(res, out), encoding="utf-8")
