"""The training pipeline behind `rcs train`: data → split by run → fit → export → parity →
the paper's Table 2 beside the noise floor. Seeded and single-threaded (reproducible, and the
machine is shared)."""

from __future__ import annotations

import copy
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import structlog
import torch
from tqdm import tqdm

from firmware_shims.world.plant import PlantSpec
from slave_daemon.compensation.features import FEATURES
from slave_daemon.compensation.plant_model import plant_id
from tools.training.dataset import (
    Dataset,
    errors,
    load_steplogs,
    oracle_predictions,
    split_by_run,
)
from tools.training.export import OPSET, export, parity
from tools.training.models import ModelConfig, StepResponseNet

log = structlog.get_logger("training")

TEST_FRACTION = 0.3
#: the paper's Table 2 (test set, mm and mm²)
PAPER_TABLE2 = {
    "lstm": {"mae_mm": 0.0825, "mse_mm2": 0.0958},
    "gru": {"mae_mm": 0.0906, "mse_mm2": 0.0964},
}


@dataclass
class FitResult:
    model: StepResponseNet
    history: list[dict[str, float]] = field(default_factory=list)
    seconds: float = 0.0


def _tensors(ds: Dataset) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.from_numpy(ds.x), torch.from_numpy(ds.y.astype(np.float32))


def fit(
    train: Dataset,
    config: ModelConfig,
    seed: int,
    progress: bool = True,
    init: StepResponseNet | None = None,
) -> FitResult:
    """Train on `train`; `init`: start from that model (a copy: its weights and its scaling,
    so a fine-tuned model keeps the representation it was pre-trained in)."""
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    if config.val_fraction > 0 and train.n_runs >= 2:
        tr_mask, val_mask = split_by_run(train, config.val_fraction, seed + 1)
        fit_ds, val_ds = train.subset(tr_mask), train.subset(val_mask)
    else:
        fit_ds, val_ds = train, None
    x, y = _tensors(fit_ds)
    if init is not None:
        model = copy.deepcopy(init)
    else:
        model = StepResponseNet(config, len(FEATURES))
        model.fit_scaling(x, y)
    target = model.scaled_target(x, y)
    xv, tv = (None, None)
    if val_ds is not None:
        xv, yv = _tensors(val_ds)
        tv = model.scaled_target(xv, yv)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = _schedule(opt, config, math.ceil(len(x) / config.batch_n) * config.epochs_n)
    gen = torch.Generator().manual_seed(seed)
    history: list[dict[str, float]] = []
    t0 = time.perf_counter()
    bar = tqdm(
        range(config.epochs_n),
        desc=f"train {config.arch}",
        unit="epoch",
        disable=not progress,
        leave=False,
    )
    for epoch in bar:
        model.train()
        order = torch.randperm(len(x), generator=gen)
        total = 0.0
        for i in range(0, len(x), config.batch_n):
            idx = order[i : i + config.batch_n]
            opt.zero_grad()
            loss = torch.mean((model.raw(x[idx]) - target[idx]) ** 2)
            loss.backward()
            opt.step()
            if sched is not None:
                sched.step()
            total += loss.item() * len(idx)
        row = {"epoch": epoch + 1, "loss": total / len(x)}
        if xv is not None:
            model.eval()
            assert tv is not None
            with torch.no_grad():
                row["val_loss"] = float(torch.mean((model.raw(xv) - tv) ** 2))
        history.append(row)
        bar.set_postfix({k: f"{v:.4g}" for k, v in row.items() if k != "epoch"})
    model.eval()
    return FitResult(model, history, time.perf_counter() - t0)


def _schedule(
    opt: torch.optim.Optimizer, config: ModelConfig, batches_n: int
) -> torch.optim.lr_scheduler.LambdaLR | None:
    """The cosine decay of `config.lr_final_ratio`, stepped once a batch (None: constant)."""
    r = config.lr_final_ratio
    if r is None:
        return None

    def factor(k: int) -> float:
        return r + (1.0 - r) * 0.5 * (1.0 + math.cos(math.pi * min(k / batches_n, 1.0)))

    return torch.optim.lr_scheduler.LambdaLR(opt, factor)


def predict(model: StepResponseNet, ds: Dataset) -> np.ndarray:
    with torch.no_grad():
        return model(torch.from_numpy(ds.x)).numpy().astype(float)


def train_and_export(
    steplogs: list[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    config: ModelConfig,
    *,
    seed: int = 0,
    oracle_plant: PlantSpec | None = None,
    displacement_column: str = "cmd_mm",
    progress: bool = True,
    extra_meta: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train, export and verify one model; returns the report (also stored in the artefact's
    `training` metadata, less the timings)."""
    ds = load_steplogs(steplogs, displacement_column)
    train_mask, test_mask = split_by_run(ds, TEST_FRACTION, seed)
    train, test = ds.subset(train_mask), ds.subset(test_mask)
    result = fit(train, config, seed, progress)
    pred = predict(result.model, test)
    metrics: dict[str, Any] = {
        "test": errors(pred, test.y),
        "uncompensated": errors(test.u_mm, test.y),  # "the slave does what it is told"
    }
    if oracle_plant is not None:
        metrics["noise_floor"] = errors(oracle_predictions(test, oracle_plant), test.y)
    training = {
        "config": config.model_dump(),
        "seed": seed,
        "features": list(FEATURES),
        "displacement_column": displacement_column,
        "data": ds.sources,
        "split": {
            "by": "run",
            "test_fraction": TEST_FRACTION,
            "train_steps_n": train.n,
            "test_steps_n": test.n,
            "train_runs_n": train.n_runs,
            "test_runs_n": int(np.unique(test.run_key).size),
        },
        "metrics": metrics,
        "final_loss": result.history[-1] if result.history else {},
        "exporter": f"torch.onnx legacy (dynamo=False), opset {OPSET}",
        "torch": torch.__version__,
        **({"plant_id": plant_id(oracle_plant)} if oracle_plant is not None else {}),
        **(extra_meta or {}),
    }
    model_id = export(result.model, out, domain=train.domain(), training=training)
    diff = parity(result.model, out, test.x)
    log.info(
        "trained",
        model_id=model_id,
        path=str(out),
        test_mae_mm=metrics["test"]["mae_mm"],
        parity_max_abs=diff,
        fit_s=round(result.seconds, 2),
    )
    return {
        "model_id": model_id,
        "path": str(out),
        "parity_max_abs": diff,
        "fit_s": result.seconds,
        "history": result.history,
        **training,
    }


def table2(report: dict[str, Any]) -> str:
    """The paper's Table 2 form, with this model's row, the noise floor and the paper's rows."""
    m = report["metrics"]
    arch = report["config"]["arch"].upper()
    rows = [("model", "MAE (mm)", "MSE (mm²)")]
    rows.append(
        (
            f"{arch} (this run, {report['model_id']})",
            f"{m['test']['mae_mm']:.4f}",
            f"{m['test']['mse_mm2']:.3g}",
        )
    )
    if "noise_floor" in m:
        rows.append(
            (
                "noise floor (oracle, true plant)",
                f"{m['noise_floor']['mae_mm']:.4f}",
                f"{m['noise_floor']['mse_mm2']:.3g}",
            )
        )
    rows.append(
        (
            "uncompensated (prediction = command)",
            f"{m['uncompensated']['mae_mm']:.4f}",
            f"{m['uncompensated']['mse_mm2']:.3g}",
        )
    )
    for name, p in PAPER_TABLE2.items():
        rows.append(
            (f"paper {name.upper()} (Table 2)", f"{p['mae_mm']:.4f}", f"{p['mse_mm2']:.4f}")
        )
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = ["| " + " | ".join(c.ljust(w[i]) for i, c in enumerate(r)) + " |" for r in rows]
    lines.insert(1, "|" + "|".join("-" * (x + 2) for x in w) + "|")
    split = report["split"]
    lines.append(
        f"test set: {split['test_steps_n']} steps in {split['test_runs_n']} runs never "
        f"seen in training; onnxruntime vs torch max |Δ| = "
        f"{report['parity_max_abs']:.2g} mm"
    )
    return "\n".join(lines)
