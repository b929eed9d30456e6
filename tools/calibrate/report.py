"""The calibration report: one markdown file with plots (per-step errors before and after
beside the oracle's, the position error along a stroke, the training curves) and the
analysis' findings (its own report is linked)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tools.calibrate.design import speed_note
from tools.evaluation.floor import ratio_to_floor
from tools.inprocess import RunTrace


def _f(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "–" if v is None else str(v)


def _plots(traces: dict[str, list[RunTrace]], training: dict[str, Any], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    colors = {
        "before": "tab:red",
        "after": "tab:blue",
        "oracle_repeat": "tab:olive",
        "oracle_hair": "tab:gray",
        "same_noise_before": "salmon",
        "same_noise_after": "tab:cyan",
        "same_noise_oracle": "tab:green",
    }
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    names = list(traces)
    data = [np.concatenate([np.abs(t.step_error_mm) for t in traces[n]]) for n in names]
    labels = [n.replace("same_noise_", "twin ") for n in names]
    a.boxplot(data, tick_labels=labels)
    a.tick_params(axis="x", labelrotation=30, labelsize=7)
    a.set_yscale("log")
    a.set_ylabel("|slave displacement − command| per step (mm)")
    a.set_title("validation: per-step error", fontsize=9)
    for n, label in zip(names, labels, strict=True):
        t = traces[n][0]
        b.plot(
            np.arange(1, len(t.cmd_mm) + 1),
            t.position_error_mm,
            "o-",
            ms=3,
            color=colors.get(n),
            label=label,
        )
    b.axhline(0.0, color="k", lw=0.5)
    b.set_xlabel("step (run 0, 120 mm in 3–5 mm steps)")
    b.set_ylabel("slave − master position (mm)")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "validation.png", dpi=110)
    plt.close(fig)
    made.append("validation.png")
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, v in training.get("variants", {}).items():
        hist = v.get("history", [])
        ax.plot([h["epoch"] for h in hist], [h["loss"] for h in hist], label=name)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("training loss (scaled MSE)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "training.png", dpi=110)
    plt.close(fig)
    made.append("training.png")
    return made


def markdown(result: dict[str, Any], plots: list[str]) -> str:
    d = result["design"]
    an = result.get("analysis", {})
    tr = result.get("training", {})
    m = tr.get("metrics", {})
    verdict = "**accepted**" if result["accepted"] else "**refused**"
    lines = [
        "# rcs calibrate",
        "",
        f"Candidate `{result['model_id']}` {verdict}; deployed: {result['deployed']}. Active "
        f"model before `{result['active_model_id_before']}`, after "
        f"`{result['active_model_id_after']}`.",
        "",
        "## Excitation",
        "",
        f"{result['steps_recorded']} steps in {result['runs_recorded']} runs recorded with the "
        f"compensation off (design: {d['steps_n']} steps, {d['size_mm_min']:.2f}–"
        f"{d['size_mm_max']:.2f} mm at {d['speed_mm_s_min']:.1f}–{d['speed_mm_s_max']:.1f} "
        f"mm/s, {d['reversals_n']} reversals, {d['dwells_n']} dwells, blocks {d['blocks']}; "
        f"about {d['real_time_s'] / 60:.1f} min on the real robot at these speeds), each run "
        f"begun by an unrecorded take-up move ({result.get('take_ups_n', 0)} of them). Step log: "
        f"`{result['steplog']}`.",
        "",
        *(
            [f"{speed_note(result['excitation_speed']).capitalize()}.", ""]
            if result.get("excitation_speed")
            else []
        ),
        "## Analysis (`rcs analyze`)",
        "",
    ]
    if an.get("error"):
        lines += [f"Not available: {an['error']}.", ""]
    else:
        eff = (
            ", ".join(
                f"{e['name']} " + ", ".join(f"{k} {v:.4g}" for k, v in e["params"].items())
                for e in an.get("effects", [])
            )
            or "none"
        )
        lines += [
            f"Effects found: {eff}. Noise σ {an['noise']['sigma_mm']:.4g} mm. Held-out "
            f"RMSE {an['baseline']['rmse_mm']:.4g} → {an['extended']['rmse_mm']:.4g} mm; "
            f"unexplained structure: {an['unexplained']} {an.get('unexplained_by') or ''}."
            f" Full report: `{an.get('report')}`.",
            "",
        ]
    lines += [
        "## Training",
        "",
        f"Candidate kind: **{tr.get('kind')}** — {tr.get('kind_reason')}. GRU variant: "
        f"**{tr.get('variant')}** — {tr.get('variant_reason')}.",
        "",
        "| variant | training steps | held-out MAE (mm) | max (mm) | fit (s) |",
        "|---|---|---|---|---|",
    ]
    for name, v in tr.get("variants", {}).items():
        lines.append(
            f"| {name} | {v['train_steps_n']} | {_f(v['held_out']['mae_mm'])} | "
            f"{_f(v['held_out']['max_mm'])} | {_f(v['fit_s'])} |"
        )
    for key, label in (
        ("extended_plant", "extended plant (rcs analyze on the training runs) as predictor"),
        ("plant_plus_learned", "that plant + a GRU learned on what it gets wrong"),
        ("noise_floor", "noise floor (oracle, true plant)"),
        ("uncompensated", "uncompensated (prediction = command)"),
    ):
        if key in m:
            lines.append(f"| {label} | – | {_f(m[key]['mae_mm'])} | {_f(m[key]['max_mm'])} | – |")
    lines += [
        "",
        "## Validation (the paper's in-RCS experiment through the slave)",
        "",
        "| model | per-step max | per-step median | end-of-stroke max | ÷ floor (step / end) "
        "| runs |",
        "|---|---|---|---|---|---|",
    ]
    floor = result.get("floor")
    blocks = [("before", result.get("before")), ("after", result.get("after"))]
    same = result.get("same_noise") or {}
    blocks += [(f"{k}, twin (same noise)", same.get(k)) for k in ("before", "after", "oracle")]
    blocks.append(("oracle again, twin (new noise)", result.get("oracle_repeat")))
    blocks.append(("oracle a hair off (1e-5), twin (same noise)", result.get("oracle_hair")))
    for name, b in blocks:
        if b:
            r = ratio_to_floor(b, floor) if floor else None
            lines.append(
                f"| {name} | {_f(b['step_max_mm'])} | {_f(b['step_median_mm'])} | "
                f"{_f(b['end_max_mm'])} | "
                + (f"{r['step_max']:.2f}× / {r['end_max']:.2f}×" if r else "–")
                + f" | {b['runs_n']} |"
            )
    if floor:
        lines += [
            f"| noise floor ({floor['source']}: its noise and the {floor['step_mm']:.3f} mm "
            f"drive step alone, median of {floor['draws_n']} draws) | "
            f"{_f(floor['step_max_mm'])} | {_f(floor['step_median_mm'])} | "
            f"{_f(floor['end_max_mm'])} | 1× | – |"
        ]
    if same:
        lines += [
            "",
            "The twins are fresh simulated robots on the same plant and noise seed: the same "
            "strokes meet the same noise step for step, so their rows differ by the "
            "compensation alone.",
        ]
    acc = result["acceptance"]
    lines += [
        "",
        "Acceptance (paired by run, the gain must exceed "
        "2 standard errors of the run-to-run differences): "
        + "; ".join(
            f"{k}: gain {v['gain_mm']:+.4f} mm, se {v['se_mm']:.4f} mm, "
            f"{'better' if v['better'] else 'not better'}"
            for k, v in acc.items()
        )
        + ".",
        "",
    ]
    lines += ["## Time per stage", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in result["stages_s"].items()]
    lines.append("")
    lines += [f"![{p}]({p})" for p in plots]
    lines.append("")
    return "\n".join(lines)


def write_report(
    result: dict[str, Any],
    traces: dict[str, list[RunTrace]],
    training: dict[str, Any],
    out_dir: Path,
) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    plots = _plots(traces, training, out_dir)
    path = out_dir / "REPORT.md"
    path.write_text(markdown(result, plots), encoding="utf-8")
    return path
