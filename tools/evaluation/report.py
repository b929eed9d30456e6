"""The evaluation's markdown report and its plots (matplotlib Agg), in the style of the paper's
Figure 13 (in silico: trajectories above, per-step error below, original against final) and
Figure 16 (in RCS: master against slave along 120 mm)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tools.evaluation.experiments import TABLE3
from tools.inprocess import RunTrace

COLUMNS = (
    ("step_error_min_mm", "step min"),
    ("step_error_median_mm", "step median"),
    ("step_error_max_mm", "step max"),
    ("vs_oracle_step_max", "max / oracle"),
    ("vs_floor_step_max", "max / floor"),
    ("position_error_max_mm", "position max"),
    ("end_error_median_mm", "end median"),
    ("end_error_max_mm", "end max"),
    ("vs_floor_end_max", "end max / floor"),
)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def _paper_line(paper: dict) -> str:
    if "final_error_max_mm" in paper:
        return (
            f"paper ({paper['model']}): final error per step {paper['final_error_min_mm']}"
            f"–{paper['final_error_max_mm']} mm"
        )
    return f"paper ({paper['model']}): resultant final error {paper['final_error_mm']} mm"


def markdown(result: dict[str, Any], plots: dict[str, str]) -> str:
    lines = [
        "# rcs evaluate: compensation against the paper",
        "",
        f"{result['runs_n']} seeded runs per compensator and experiment (seed "
        f"{result['seed']}). Errors in mm, absolute values. *step* = the slave's "
        "displacement minus the command (the paper's final error per step); *position* "
        "= slave minus master along the stroke; *end* = at the end of the stroke; "
        "*max / oracle* = step max over the oracle's (the same inversion on the true "
        "plant, with the same feedback setting); *floor* = the noise floor, what the "
        "robot's noise alone leaves under the same strokes and feedback setting (the true "
        "plant's inversion on the noise-only robot, the median of 16 draws; "
        "tools/evaluation/floor.py). `+fb` = with the feedback trim.",
        "",
    ]
    for name, exp in result["experiments"].items():
        lines += [
            f"## {exp['title']}",
            "",
            f"Plant: {exp['plant']} (`{exp['plant_id']}`). {_paper_line(exp['paper'])} "
            f"({exp['figure']}). Path: {exp['path']}.",
            "",
            "Noise floor (per-step max / end-of-stroke max): "
            + "; ".join(
                f"{k.replace('_', ' ')} {_fmt(f['step_max_mm'])} / {_fmt(f['end_max_mm'])} mm"
                for k, f in exp.get("noise_floor", {}).items()
            )
            + ".",
            "",
        ]
        lines.append("| compensator | " + " | ".join(c[1] for c in COLUMNS) + " |")
        lines.append("|---" * (len(COLUMNS) + 1) + "|")
        for cname, row in exp["compensators"].items():
            lines.append(f"| {cname} | " + " | ".join(_fmt(row[c[0]]) for c in COLUMNS) + " |")
        lines += [
            "",
            "Models: "
            + "; ".join(
                f"{v} `{m['model_id']}` ({m['origin']}, test MAE {_fmt(m['test_mae_mm'])} mm, "
                f"noise floor {_fmt(m['noise_floor_mae_mm'])} mm)"
                for v, m in exp["models"].items()
            ),
            "",
        ]
        if name in plots:
            lines += [f"![{exp['figure']}]({plots[name]})", ""]
    lb = result.get("loopback")
    if lb:
        lines += ["## Through the real daemons (`rcs loopback` processes)", ""]
        if "error" in lb:
            lines += [f"Not run: {lb['error']}", ""]
        else:
            lines += [
                f"{lb['compensator']} on the reference robot, {lb['runs_n']} run(s), "
                f"{lb['steps_n']} steps: step error max {_fmt(lb['step_error_max_mm'])}, "
                f"median {_fmt(lb['step_error_median_mm'])}; end-of-stroke max "
                f"{_fmt(lb['end_error_max_mm'])} mm.",
                "",
            ]
    if result.get("targets"):
        lines += [
            "## Targets (reference robot, in RCS)",
            "",
            "| compensator | step max | ≤ 0.04 | max / oracle | ≤ 1.2× | end max | end < 0.05 |",
            "|---|---|---|---|---|---|---|",
        ]
        for cname, t in result["targets"].items():
            lines.append(
                f"| {cname} | {_fmt(t['step_error_max_mm'])} | "
                f"{'yes' if t['at_or_below_paper_0.04'] else 'no'} | "
                f"{_fmt(t['vs_oracle_step_max'])} | "
                f"{'yes' if t['within_1.2x_oracle'] else 'no'} | "
                f"{_fmt(t['end_error_max_mm'])} | "
                f"{({True: 'yes', False: 'no'}).get(t.get('end_below_0.05'), '–')} |"
            )
        lines.append("")
    lines += [
        "## Table 3 of the paper (maximum error of published controllers)",
        "",
        "| controller | experiment | max error (mm) |",
        "|---|---|---|",
    ]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in TABLE3]
    rcs = result["experiments"].get("in_rcs")
    if rcs:
        for cname in ("inverse-gru+fb", "oracle+fb"):
            if cname in rcs["compensators"]:
                lines.append(
                    f"| this project: {cname} | in-RCS (simulated reference robot) | "
                    f"{_fmt(rcs['compensators'][cname]['position_error_max_mm'])} "
                    "(position) |"
                )
    lines.append("")
    return "\n".join(lines)


def _plot_pair(ax_top, ax_bot, base: RunTrace, comp: RunTrace, label: str) -> None:
    k = np.arange(1, len(base.cmd_mm) + 1)
    ax_top.plot(k, base.target_mm, "k-", label="master")
    ax_top.plot(k, base.after_mm, "r--", label="slave, uncompensated")
    ax_top.plot(k, comp.after_mm, "b:", label=f"slave, {label}")
    ax_top.set_ylabel("position (mm)")
    ax_top.legend(fontsize=8)
    ax_bot.bar(k - 0.2, np.abs(base.step_error_mm), 0.4, color="r", label="original error")
    ax_bot.bar(k + 0.2, np.abs(comp.step_error_mm), 0.4, color="b", label="final error")
    ax_bot.set_xlabel("step")
    ax_bot.set_ylabel("|error| per step (mm)")
    ax_bot.legend(fontsize=8)


def plots(
    result: dict[str, Any], traces: dict[str, dict[str, list[RunTrace]]], out_dir: Path
) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = {}
    choice = {
        "in_silico_s1.0": "inverse-gru",
        "in_silico_s1.5": "inverse-lstm",
        "in_rcs": "inverse-gru+fb",
    }
    for name, tr in traces.items():
        comp = choice.get(name)
        if comp not in tr:
            comp = next((c for c in tr if c.startswith("inverse")), None)
        if comp is None or "none" not in tr:
            continue
        fig, (a, b) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
        _plot_pair(a, b, tr["none"][0], tr[comp][0], comp)
        exp = result["experiments"][name]
        a.set_title(f"{exp['figure']} style: {exp['title']} (run 0)", fontsize=9)
        fig.tight_layout()
        fname = f"{name}.png"
        fig.savefig(out_dir / fname, dpi=110)
        plt.close(fig)
        made[name] = fname
    return made


def write_report(result: dict[str, Any], traces: dict, out_dir: str | Path) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    made = plots(result, traces, out)
    path = out / "REPORT.md"
    path.write_text(markdown(result, made), encoding="utf-8")
    return path
