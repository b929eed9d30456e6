"""`rcs bench adaptation`: the learned residual fine-tuned from a pre-trained model against one
trained from scratch, by excitation budget (the paper's neural adaptation, steps-to-target).

The residual model learns what the identified physics gets wrong (`train_residual`, the
calibrate candidate "plant+gru"). Pre-training: the reference robot and simulated robots with
world-only physics of other sizes and kinds, each recorded in-process (tools/training/record,
the "wide" design) with its library part as the plant. Each target robot (a bench robot with
world-only physics the pre-training never saw at these parameters) is recorded at every budget
(250, 500, 1,000, 2,000 steps; 70 % of the runs train, early stopping none), and both models are
scored on a separate recording of it (held-out MAE of plant + learned, beside the plant alone
and the world's oracle: the floor of prediction). The plant is the target's library part, as
if the analysis had found it exactly, so the curve measures the learning alone.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from tools.bench import BenchResult

NAME = "adaptation"
DESCRIPTION = "learned residual: fine-tuned from pre-training vs from scratch, by excitation budget"
#: steps-to-target: the first budget whose held-out MAE is within this of the world oracle's
TARGET_RATIO = 1.5

#: pre-training robots: the reference robot and world-only physics at other sizes
PRETRAIN_WORLDS: dict[str, list[dict[str, Any]]] = {
    "reference": [],
    "dahl-small": [{"kind": "dahl_hysteresis", "width_mm": 0.04, "length_mm": 0.3}],
    "dahl-long": [{"kind": "dahl_hysteresis", "width_mm": 0.12, "length_mm": 1.0}],
    "leads": [{"kind": "direction_lead", "forward_ratio": 0.01, "backward_ratio": -0.02}],
    "cap-slip": [
        {"kind": "speed_limit", "max_mm_s": 18.0, "dwell_s": 0.03},
        {"kind": "accel_slip", "knee_mm_s2": 20.0, "loss_mm_per_mm_s2": 0.0005},
    ],
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robots", default="hysteresis,two-leads", help="target bench robots")
    parser.add_argument("--budgets", default="250,500,1000,2000", help="excitation steps")
    parser.add_argument("--pretrain-steps", type=int, default=2000, help="per pre-training robot")
    parser.add_argument("--test-steps", type=int, default=1000, help="the scoring recording")
    parser.add_argument("--epochs", type=int, default=60, help="epochs of every fit")
    parser.add_argument("--seed", type=int, default=0, help="seed of the robots and training")
    parser.add_argument("--plot", help="write the steps-to-target curve (PNG) here")


def _record(spec: Any, steps_n: int, seed: int, work: Path, name: str) -> Any:
    from tools.training.dataset import load_steplogs
    from tools.training.record import record

    path = work / f"{name}.csv"
    record(spec, path, per_value_n=max(1, steps_n // 8), seed=seed, design="wide", progress=False)
    return load_steplogs([path])


def _library(spec: Any) -> Any:
    return spec.model_copy(update={"world": []})


def run(args: argparse.Namespace) -> BenchResult:
    from firmware_shims.world.plant import PlantSpec
    from tools.bench.calibrate import REF_EFFECTS, REF_SIGMA_MM, ROBOTS, robot_plant
    from tools.calibrate.pipeline import quiet_logs
    from tools.calibrate.train import CANDIDATE, concat_datasets, residual_dataset
    from tools.training.dataset import oracle_predictions, split_by_run
    from tools.training.fit import fit, predict
    from tools.training.models import PAPER_CONFIGS

    quiet_logs()
    names = [n.strip() for n in args.robots.split(",") if n.strip()]
    unknown = [n for n in names if n not in ROBOTS or not ROBOTS[n].get("world")]
    if unknown:
        known = [n for n in ROBOTS if ROBOTS[n].get("world")]
        raise SystemExit(f"rcs bench adaptation: not a world robot: {unknown}; known: {known}")
    budgets = [int(b) for b in args.budgets.split(",")]
    config = PAPER_CONFIGS["gru"].model_copy(update={**CANDIDATE, "epochs_n": args.epochs})
    rows: list[dict[str, Any]] = []
    figures: dict[str, Any] = {"budgets": budgets, "epochs": args.epochs, "robots": {}}
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="rcs-bench-adaptation-") as tmp:
        work = Path(tmp)
        parts = []
        for i, (name, world) in enumerate(PRETRAIN_WORLDS.items()):
            spec = PlantSpec.model_validate(
                {"sigma_mm": REF_SIGMA_MM, "effects": REF_EFFECTS, "world": world}
            )
            ds = _record(spec, args.pretrain_steps, args.seed + 100 + i, work, f"pre-{name}")
            parts.append(residual_dataset(ds, _library(spec)))
        pre = parts[0]
        for p in parts[1:]:
            pre = concat_datasets(pre, p)
        pretrained = fit(pre, config, args.seed, progress=False).model
        figures["pretrain_steps_n"] = pre.n
        figures["pretrain_s"] = round(time.monotonic() - t0, 1)
        for name in names:
            spec = robot_plant(name)
            lib = _library(spec)
            test = _record(spec, args.test_steps, args.seed + 500, work, f"test-{name}")
            plant_test = oracle_predictions(test, lib)
            plant_mae = float(np.mean(np.abs(plant_test - test.y)))
            oracle_mae = float(np.mean(np.abs(oracle_predictions(test, spec) - test.y)))
            curve: dict[str, dict[int, float]] = {"fine-tuned": {}, "from scratch": {}}
            for n in budgets:
                ds = _record(spec, n, args.seed + n, work, f"{name}-{n}")
                tr, _ = split_by_run(ds, 0.3, args.seed)
                train = residual_dataset(ds.subset(tr), lib)
                for label, init in (("fine-tuned", pretrained), ("from scratch", None)):
                    model = fit(train, config, args.seed + 1, progress=False, init=init).model
                    pred = plant_test + predict(model, test) - test.u_mm
                    curve[label][n] = float(np.mean(np.abs(pred - test.y)))
            target = TARGET_RATIO * oracle_mae
            to_target = {
                label: next((n for n in budgets if c[n] <= target), None)
                for label, c in curve.items()
            }
            for label, c in curve.items():
                rows.append(
                    {
                        "robot": name,
                        "model": label,
                        **{f"{n} steps MAE mm": c[n] for n in budgets},
                        "steps to target": to_target[label] or f"> {budgets[-1]}",
                    }
                )
            for label, mae in (("plant alone", plant_mae), ("world oracle", oracle_mae)):
                rows.append(
                    {
                        "robot": name,
                        "model": label,
                        **{f"{n} steps MAE mm": mae for n in budgets},
                        "steps to target": "–",
                    }
                )
            figures["robots"][name] = {
                "curve": curve,
                "plant_mae_mm": plant_mae,
                "oracle_mae_mm": oracle_mae,
                "target_mae_mm": target,
                "steps_to_target": to_target,
            }
    figures["wall_s"] = round(time.monotonic() - t0, 1)
    if args.plot:
        _plot(figures, Path(args.plot))
    notes = [
        f"pre-trained on {figures['pretrain_steps_n']} steps of {len(PRETRAIN_WORLDS)} robots "
        f"({', '.join(PRETRAIN_WORLDS)}); target: held-out MAE ≤ {TARGET_RATIO}× the world "
        f"oracle's; {figures['wall_s']:.0f} s in all"
    ]
    return BenchResult(NAME, rows, figures, notes)


def _plot(figures: dict[str, Any], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    robots = figures["robots"]
    fig, axes = plt.subplots(1, len(robots), figsize=(5 * len(robots), 3.6), squeeze=False)
    for ax, (name, r) in zip(axes[0], robots.items(), strict=True):
        for label, c in r["curve"].items():
            ns = sorted(int(k) for k in c)
            ax.plot(ns, [c[n] for n in ns], "o-", label=label)
        ax.axhline(r["plant_mae_mm"], color="tab:red", ls=":", label="plant alone")
        ax.axhline(r["oracle_mae_mm"], color="k", ls="--", label="world oracle")
        ax.axhline(r["target_mae_mm"], color="tab:gray", lw=0.8, label="target")
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(figures["budgets"], [str(b) for b in figures["budgets"]])
        ax.set_xlabel("excitation steps")
        ax.set_ylabel("held-out MAE, plant + learned (mm)")
        ax.set_title(name, fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
