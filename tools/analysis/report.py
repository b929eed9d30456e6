"""OUT.json, the markdown report and its PNG plots for one `rcs analyze` run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tools.analysis.core import AnalysisResult
from tools.analysis.diagnostics import Binned
from tools.analysis.parallel import pmap
from tools.analysis.schema import AnalysisOut, EffectReport, Indistinguishable, RejectedEffect


def to_out(
    res: AnalysisResult, steplog: str, plant_file: str | None, settings: dict[str, Any]
) -> AnalysisOut:
    return AnalysisOut(
        steplog=steplog,
        n_steps=res.data.n_steps,
        n_runs=res.data.n_runs,
        effects=res.effects,
        noise=res.noise,
        baseline=res.baseline,
        extended=res.extended,
        gain=res.gain,
        unexplained=res.unexplained,
        unexplained_by=res.unexplained_by,
        unexplained_detail=res.details,
        rejected=[
            RejectedEffect(
                effect=r.effect,
                params=r.params,
                reason=r.reason,
                heldout_gain_nats=r.gain_nats,
                z=r.z,
            )
            for r in res.rejections
        ],
        indistinguishable=[Indistinguishable(**t) for t in res.selection.ties],
        scheme=res.scheme,
        run_labels=list(res.data.run_label),
        diagnostics_baseline=res.diag_baseline.p_values(),
        diagnostics_extended=res.diag_extended.p_values(),
        selection=res.selection.trace,
        plant_file=plant_file,
        settings=settings,
    )


#: the residual scatter draws at most this many steps per series: a 324-pixel panel shows no
#: more, and drawing 20,000 markers twice was a third of the report's time
SCATTER_MAX = 2500
DPI = 80


def _plt() -> Any:
    """pyplot on the Agg backend, imported only when a report draws plots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _thin(n: int, most: int = SCATTER_MAX) -> np.ndarray:
    """Evenly spaced indices of at most `most` of `n` points (all of them when fewer)."""
    if n <= most:
        return np.arange(n)
    return np.linspace(0, n - 1, most).astype(np.int64)


def _binned_plot(ax: Any, b: Binned, label: str, color: str) -> None:
    ax.errorbar(
        b.centers,
        b.means,
        yerr=1.96 * np.asarray(b.ses),
        fmt="o-",
        ms=3,
        color=color,
        label=f"{label} (p={b.p_value:.2g})",
        capsize=2,
    )


def plot_residuals(res: AnalysisResult, path: Path) -> None:
    plt = _plt()
    ext = {b.variable: b for b in res.diag_extended.binned}
    panels = [b for b in res.diag_baseline.binned if b.variable in ext]
    n_cols = 4
    n_rows = (len(panels) + 1 + n_cols - 1) // n_cols
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(3.6 * n_cols, 3.1 * n_rows), squeeze=False)
    for ax in axes.ravel()[len(panels) + 1 :]:
        ax.set_visible(False)
    for k, (ax, bb) in enumerate(zip(axes.ravel(), panels, strict=False)):
        be = ext[bb.variable]
        _binned_plot(ax, bb, "baseline", "tab:red")
        _binned_plot(ax, be, "extended", "tab:blue")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_xlabel(bb.variable)
        if k % n_cols == 0:  # one label a row: every panel plots the same quantity
            ax.set_ylabel("mean residual · sign(u) (mm)")
        ax.legend(fontsize=6)
    # last panel: residual against position modulo the best candidate period (a thinned
    # scatter, rasterised: the panel cannot show more points than it has pixels)
    ax = axes.ravel()[len(panels)]
    d = res.data
    m = np.flatnonzero(d.moving)
    m = m[_thin(m.size)]
    per = res.diag_baseline.period_mm
    phase = (d.x_before_mm[m] % per) / per
    for resid, color, label in (
        (res.baseline_resid, "tab:red", "baseline"),
        (res.extended_resid, "tab:blue", "extended"),
    ):
        ax.plot(phase, resid[m], ".", ms=1.5, color=color, alpha=0.4, label=label, rasterized=True)
    ax.set_xlabel(f"position modulo {per:.3g} mm (fraction)")
    ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(
        "Residuals (along the step's direction) binned by each variable, 95 % bars; "
        "Kruskal–Wallis p"
    )
    # fixed margins: tight_layout draws the 13-panel figure once more only to measure it
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.07, top=0.93, wspace=0.32, hspace=0.45)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def plot_noise(res: AnalysisResult, path: Path) -> None:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    lags = np.arange(1, len(res.diag_baseline.acf) + 1)
    n = max(res.data.n_steps, 1)
    a1.bar(
        lags - 0.2,
        res.diag_baseline.acf,
        0.4,
        color="tab:red",
        label=f"baseline (Ljung–Box p={res.diag_baseline.ljung_box_p:.2g})",
    )
    a1.bar(
        lags + 0.2,
        res.diag_extended.acf,
        0.4,
        color="tab:blue",
        label=f"extended (Ljung–Box p={res.diag_extended.ljung_box_p:.2g})",
    )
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
    a2.hist(
        sb,
        bins,
        density=True,
        histtype="step",
        color="tab:red",
        lw=1.5,
        label=f"baseline simulated (W1={res.baseline.wasserstein_mm:.3g} mm)",
    )
    a2.hist(
        se,
        bins,
        density=True,
        histtype="step",
        color="tab:blue",
        lw=1.5,
        label=f"extended simulated (W1={res.extended.wasserstein_mm:.3g} mm)",
    )
    a2.set_xlabel("per-step error d − u (mm)")
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def plot_trajectories(res: AnalysisResult, path: Path, n: int = 3) -> None:
    """Cumulative sent displacement vs measured vs open-loop predicted slave position, as in
    the paper's Figures 5 and 7. The black line is what the slave was told to move (Σ sent
    steps from the run's measured start), not the master's position: with compensation on,
    the two differ."""
    plt = _plt()
    d = res.data
    runs = np.argsort(-d.layout.length, kind="stable")[:n]
    fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs), 3.8), squeeze=False)
    for ax, r in zip(axes[0], runs, strict=True):
        a, ln = int(d.layout.first[r]), int(d.layout.length[r])
        sl = slice(a, a + ln)
        k = np.arange(ln + 1)
        s0 = d.start_mm[r]
        sent = np.concatenate([[s0], d.x_after_mm[sl]])
        meas = np.concatenate([[s0], s0 + np.cumsum(d.d_mm[sl])])
        ax.plot(k, sent, "k-", lw=1, label="sent, cumulative (start + Σu)")
        ax.plot(k, meas, "o", ms=3, color="0.4", label="slave measured")
        for held, style, color, label in (
            (res.held_base, "--", "tab:red", "baseline"),
            (res.held_ext, "-", "tab:blue", "extended"),
        ):
            assert held.det is not None
            path_mm = np.concatenate([[s0], s0 + np.cumsum(held.det[sl])])
            ax.plot(k, path_mm, style, color=color, label=f"{label}: open-loop prediction")
        ax.set_xlabel("step in run")
        ax.set_ylabel("slave position (mm)")
        ax.set_title(f"run {d.run_label[r]} (held out)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def _fmt(v: float) -> str:
    return f"{v:.4g}"


#: unit suffixes of parameter names, longest first: (suffix, unit shown)
_UNITS = (
    ("_mm_per_mm", "mm/mm"),
    ("_per_m", "/m"),
    ("_mm_s", "mm/s"),
    ("_mm", "mm"),
    ("_rad", "rad"),
    ("_s", "s"),
)


def split_unit(param: str) -> tuple[str, str]:
    """`gap_mm` → ("gap", "mm"); dimensionless names keep their name and no unit."""
    for suffix, unit in _UNITS:
        if param.endswith(suffix):
            return param[: -len(suffix)], unit
    return param, ""


def effect_line(e: EffectReport) -> str:
    """`backlash gap 0.3 mm [0.28, 0.32]`: an effect with units and 95 % intervals."""
    parts = []
    for k, v in e.params.items():
        label, unit = split_unit(k)
        lo, hi = e.ci95[k]
        u = f" {unit}" if unit else ""
        parts.append(f"{label} {v:.3g}{u} [{lo:.3g}, {hi:.3g}]")
    return f"{e.name} " + ", ".join(parts)


def _params(params: dict[str, float]) -> str:
    return ", ".join(f"{k} {_fmt(v)}" for k, v in params.items())


def markdown(res: AnalysisResult, out: AnalysisOut) -> str:
    sch = res.scheme
    lines = [
        f"# rcs analyze: {out.steplog}",
        "",
        f"{out.n_runs} runs, {out.n_steps} steps. Baseline: {res.baseline_desc}.",
        "",
        f"Held out: {sch.description}, {sch.folds} folds; intervals: bootstrap of "
        f"{sch.bootstrap}, widened ×{sch.interval_widening:.3g} for {sch.n_units} "
        "independent units (t over normal quantile)."
        + (
            " Few runs: the analysis is less certain than on a log of many runs — held-out "
            "blocks of one run share its conditions, so gains and intervals rest on "
            f"{sch.n_units} blocks, not on independent strokes."
            if sch.cv != "runs"
            else ""
        ),
        "",
        "## 1. What the baseline gets wrong",
        "",
        "| diagnostic | baseline p | extended p |",
        "|---|---|---|",
    ]
    for k, pb in out.diagnostics_baseline.items():
        lines.append(f"| {k} | {pb:.3g} | {out.diagnostics_extended.get(k, float('nan')):.3g} |")
    sb, se = res.diag_baseline.shape, res.diag_extended.shape
    lines += [
        "",
        "Residual shape (baseline → extended): "
        + ", ".join(f"{k} {sb[k]:.3g} → {se[k]:.3g}" for k in sb)
        + ". A Gaussian has skew 0, excess kurtosis 0, MAE/RMSE 0.80.",
        "",
        "![residuals](residuals.png)",
        "",
        "![noise](noise.png)",
        "",
        "## 2. The cause: effects found (held-out selection, 95 % bootstrap intervals)",
        "",
    ]
    if not out.effects and out.rejected:
        lines.append(
            "No library effect is accepted as a cause (section 5 says which came "
            "closest and why it was not accepted)."
        )
    elif not out.effects:
        lines.append(
            "No effect improves the prediction of held-out runs significantly: "
            "the baseline is not rejected."
        )
    for e in out.effects:
        ps = ", ".join(
            f"`{k}` = {_fmt(v)} [{_fmt(e.ci95[k][0])}, {_fmt(e.ci95[k][1])}]"
            for k, v in e.params.items()
        )
        lines.append(f"- **{e.name}**: {ps}")
    df = "Gaussian" if out.noise.df is None else f"Student-t, df {out.noise.df:.3g}"
    lines += [
        "",
        f"Noise: sigma {out.noise.sigma_mm:.4g} mm ({df}).",
        "",
        "Selection trace (gain = held-out log-likelihood gain over the current model, "
        "z = paired over held-out units; candidates far behind the best in-sample are "
        "screened; `rejected`: won on likelihood but not a confident cause):",
        "",
        "| step | from | candidate | in-sample gain | held-out gain | z |",
        "|---|---|---|---|---|---|",
    ]
    for t in out.selection:
        if t["step"] == "forward":
            for c in t["candidates"]:
                mark = " **added**" if t.get("added") == c["effect"] else ""
                if c.get("rejected"):
                    mark += f" (rejected: {c['rejected']})"
                lines.append(
                    f"| forward | {'+'.join(t['from']) or '—'} | {c['effect']}{mark} "
                    f"| {c['insample_gain_nats']} | {c['heldout_gain_nats']} "
                    f"| {c['z']} |"
                )
        else:
            mark = " (dropped)" if t.get("dropped") else ""
            if t.get("rejected"):
                mark += f" (rejected: {t['rejected']})"
            lines.append(
                f"| backward | — | {t['effect']}{mark} | — | {t['keep_gain_nats']} | {t['z']} |"
            )
    lines += [
        "",
        "## 3. Extended plant",
        "",
        f"Written to `{out.plant_file}`.",
        "",
        "## 4. Gain on held-out runs",
        "",
        "| metric | baseline | extended |",
        "|---|---|---|",
    ]
    for k in ("rmse_mm", "mae_mm", "nll_per_step", "wasserstein_mm", "ks", "end_error_rmse_mm"):
        lines.append(
            f"| {k} | {_fmt(getattr(out.baseline, k))} | {_fmt(getattr(out.extended, k))} |"
        )
    lines += ["", "![trajectories](trajectories.png)", "", "## 5. Still unexplained", ""]
    if out.rejected:
        lines += [
            "Library effects that gained on held-out data but were not accepted as a cause:",
            "",
        ]
        lines += [f"- `{r.effect}` ({_params(r.params)}): {r.reason}" for r in out.rejected]
        lines.append("")
    if out.unexplained:
        lines += [
            "Structure remains after the extension; no library effect explains it and "
            "none is invented:",
            "",
            "| diagnostic | variable | p | closest library effect | why not accepted |",
            "|---|---|---|---|---|",
        ]
        for u in out.unexplained_detail:
            p = "—" if u.p_value is None else f"{u.p_value:.2g}"
            lines.append(
                f"| {u.diagnostic} | {u.variable} | {p} | {u.closest_effect or '—'} | {u.why_not} |"
            )
    else:
        lines.append(
            "No diagnostic shows remaining structure (Bonferroni over all tests at "
            "1 %): the residuals are consistent with independent noise."
        )
    return "\n".join(lines) + "\n"


def write_report(
    res: AnalysisResult, out: AnalysisOut, report_dir: Path, plots: bool = True
) -> None:
    report_dir.mkdir(parents=True, exist_ok=True)
    if plots:
        _plt()  # imported once, before the figures are shared between processes
        figures = (
            (plot_residuals, "residuals.png"),  # the largest first: the others fill the core
            (plot_noise, "noise.png"),
            (plot_trajectories, "trajectories.png"),
        )
        pmap(lambda fig: fig[0](res, report_dir / fig[1]), figures)
    (report_dir / "report.md").write_text(markdown(res, out), encoding="utf-8")
