"""Training the candidate: `rcs train`'s pieces (tools/training) on the recorded runs, with and
without additional data simulated from the extended plant that `rcs analyze` found, judged on
held-out *recorded* runs.

The recorded runs are split by run (70/30). Variant "recorded" fits the 70 %; variant
"recorded+simulated" fits the same 70 % plus the wide design recorded in-process from the
extended plant. The simulated data is used only when it measurably helps: the held-out steps'
|error| falls by more than twice its standard error (a paired comparison on the same steps).
Otherwise the recorded-only model is kept, and the report says which and why.

The candidate's kind is chosen the same way, on the same held-out runs: the GRU, or the
inversion of the extended plant (kind "model", a physics model the slave's store keeps like a
learned one). The GRU sees only the last three steps (no absolute position), so an effect that
depends on where the carriage is — backlash state, friction growing along the stroke, a lead
error — reaches it only through the previous step's velocity ratio; the extended plant models
those directly, but only the effects the analysis found. To judge it on runs it has not seen,
the analysis is fitted again on the training runs alone; the candidate is the kind with the
lower held-out mean |error|, and the plant deployed is the one fitted on all the runs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import structlog

from firmware_shims.world.plant import AXIS_UNITS, PlantSpec
from slave_daemon.compensation.features import FEATURES

log = structlog.get_logger("calibrate.train")

HELD_OUT_FRACTION = 0.3
#: the candidate: the shipped GRU's recipe (residual, lr 3e-3) with 2 × 32 units (the paper's
#: LSTM width) and batches of 128 for 150 epochs. Chosen by held-out MAE on the recorded runs of
#: the "lead" robot (2,000 recorded + 6,000 simulated steps, noise floor 0.0057 mm): the shipped
#: 2 × 16, batch 24, 50 epochs 0.0122 mm (114 s); batch 64, 100 epochs 0.0093; batch 128, 150
#: epochs 0.0085 (34 s); batch 256, 300 epochs 0.0091; 2 × 32, batch 128, 150 epochs 0.0072 (50 s)
CANDIDATE = {"residual": True, "lr": 3e-3, "hidden_n": 32, "batch_n": 128}
EPOCHS_N = 150
#: the residual of plant + learned differs from the candidate GRU in its batches (32) and a
#: learning rate decayed to a tenth over them: a residual must be learnt to a fraction of the
#: noise, where 150 epochs of 128 (1,650 steps of Adam at a constant 3e-3) left it 7–12 µm off
#: the truth. Chosen on the "two-leads" robot's 2,000 recorded steps (σ 6.7 µm): held-out MAE
#: 11.2 → 8.9 µm (the oracle's 6.0), off the noise-free truth on the validation's 3–5 mm steps
#: 7.6 → 4.6 µm rms, and on a stroke's short last step 11.8 → 6.7 µm rms
RESIDUAL = {"batch_n": 32, "lr_final_ratio": 0.1}
#: the candidate kind "the extended plant plus a learned model of what it gets wrong"
PLANT_GRU = "plant+gru"


def concat_datasets(a: Any, b: Any) -> Any:
    from tools.training.dataset import Dataset

    return Dataset(
        np.concatenate([a.x, b.x]),
        np.concatenate([a.y, b.y]),
        np.concatenate([a.run_key, b.run_key + a.run_key.max() + 1]),
        np.concatenate([a.u_mm, b.u_mm]),
        np.concatenate([a.v_mm_s, b.v_mm_s]),
        np.concatenate([a.start_mm, b.start_mm]),
        [*a.sources, *b.sources],
    )


def plant_on_runs(
    recorded: Path, run_keys: np.ndarray, seed: int, axis: str = "translation"
) -> PlantSpec:
    """`rcs analyze`'s extended plant fitted on some runs of the step log's `axis` rows only
    (`run_keys`: the training data set's run indices, i.e. positions in the sorted run
    labels), in the axis's unit at the top level."""
    from protocol.steplog import read_steplog
    from tools.analysis.core import analyze
    from tools.analysis.data import StepData

    cols = read_steplog(recorded, axis=axis)
    labels = np.unique(cols["run"])
    keep = np.isin(cols["run"], labels[np.unique(run_keys)])
    data = StepData.from_columns({k: np.asarray(v)[keep] for k, v in cols.items()})
    return analyze(data, None, n_boot=0, seed=seed).extended_plant


def choose_kind(
    gru_err: np.ndarray,
    plant_err: np.ndarray | None,
    kind: str,
    why_none: str = "",
    combined_err: np.ndarray | None = None,
    unit: str = "mm",
) -> tuple[str, str]:
    """GRU, plant or plant + learned residual, by held-out mean |error| on the same steps
    (`kind` "auto"), or forced (a forced plant + learned without one is the plant); the
    figures in the axis's `unit`."""
    if plant_err is None:
        return "gru", why_none or "no extended plant"
    errs = {"gru": float(np.mean(np.abs(gru_err))), "plant": float(np.mean(np.abs(plant_err)))}
    figures = (
        f"held-out mean |error| GRU {errs['gru']:.4f} {unit}, extended plant "
        f"{errs['plant']:.4f} {unit}"
    )
    if combined_err is not None:
        errs[PLANT_GRU] = float(np.mean(np.abs(combined_err)))
        figures += f", plant + learned residual {errs[PLANT_GRU]:.4f} {unit}"
    if kind != "auto":
        return (kind if kind in errs else "plant"), f"{kind} asked for ({figures})"
    return min(errs, key=lambda k: errs[k]), figures


def residual_dataset(ds: Any, plant: PlantSpec) -> Any:
    """`ds` with the target `measured − plant prediction + u`: what the shipped residual recipe
    (`u + net`) then learns is what `plant` gets wrong."""
    from dataclasses import replace

    from tools.training.dataset import oracle_predictions

    return replace(ds, y=ds.y - oracle_predictions(ds, plant) + ds.u_mm)


def train_residual(
    train: Any,
    held: Any,
    plant: PlantSpec,
    config: Any,
    seed: int,
    out: Path,
    progress: bool,
    init: Any = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """A GRU on what `plant`'s prediction gets wrong on the training runs (its target
    `measured − plant + u`, so the shipped residual recipe learns `measured − plant`), exported
    with the plant in its metadata: the slave runs it as the plant's inversion plus it (`init`:
    fine-tune that pre-trained model instead of starting from scratch). Returns the held-out
    errors of plant + learned and the artefact's report."""
    from slave_daemon.compensation.onnx import RESIDUAL_OF_PLANT
    from tools.training.dataset import errors, oracle_predictions
    from tools.training.export import export, parity
    from tools.training.fit import fit, predict

    target = residual_dataset(train, plant)
    res = fit(target, config, seed, progress, init)
    plant_held = oracle_predictions(held, plant)
    err = plant_held + (predict(res.model, held) - held.u_mm) - held.y
    training = {
        "config": config.model_dump(),
        "seed": seed,
        "features": list(FEATURES),
        RESIDUAL_OF_PLANT: plant.model_dump(mode="json"),
        "metrics": {
            "test": errors(err + held.y, held.y),
            "plant_alone": errors(plant_held, held.y),
        },
        "origin": "rcs calibrate (plant + learned residual)",
    }
    model_id = export(res.model, out, domain=target.domain(), training=training)
    return err, {
        "model_id": model_id,
        "path": str(out),
        "parity_max_abs": parity(res.model, out, held.x),
        "fit_s": round(res.seconds, 2),
        "history": res.history,
        "held_out": training["metrics"]["test"],
    }


def train_candidate(
    recorded: Path,
    out: Path,
    work: Path,
    *,
    extended: PlantSpec | None,
    sim_steps_n: int,
    epochs_n: int = EPOCHS_N,
    seed: int = 0,
    oracle: PlantSpec | None = None,
    progress: bool = True,
    kind: str = "auto",
    axis: str = "translation",
) -> dict[str, Any]:
    """Write the GRU candidate's artefact to `out`; returns the training report, with the
    candidate kind chosen on the held-out runs (`kind`: auto, or gru / plant forced).
    `axis`: the step log's rows trained on, in its unit (the rotation's degrees: the scaling
    inside the model is fitted on them); plant + learned residual is the translation's only."""
    import torch

    from tools.training.dataset import errors, load_steplogs, oracle_predictions, split_by_run
    from tools.training.export import OPSET, export, parity
    from tools.training.fit import fit, predict
    from tools.training.models import PAPER_CONFIGS

    config = PAPER_CONFIGS["gru"].model_copy(update={**CANDIDATE, "epochs_n": epochs_n})
    ds = load_steplogs([recorded], axis=axis)
    if ds.n_runs < 2:
        raise ValueError(f"{recorded}: {ds.n_runs} run(s); a split by run needs at least two")
    tr_mask, held_mask = split_by_run(ds, HELD_OUT_FRACTION, seed)
    train, held = ds.subset(tr_mask), ds.subset(held_mask)
    variants: dict[str, dict[str, Any]] = {}
    fits = {}

    def run_variant(name: str, data: Any) -> None:
        res = fit(data, config, seed, progress)
        err = predict(res.model, held) - held.y
        fits[name] = (res, data, err)
        variants[name] = {
            "train_steps_n": data.n,
            "held_out": errors(err + held.y, held.y),
            "fit_s": round(res.seconds, 2),
            "history": res.history,
        }

    run_variant("recorded", train)
    chosen, why = "recorded", "no extended plant to simulate from"
    if extended is not None and sim_steps_n > 0:
        from tools.training.record import record

        sim_path = work / "simulated_steps.csv"
        record(
            extended,
            sim_path,
            per_value_n=max(1, sim_steps_n // 8),
            seed=seed + 7,
            design="wide",
            progress=False,
        )
        run_variant("recorded+simulated", concat_datasets(train, load_steplogs([sim_path])))
        a = np.abs(fits["recorded"][2])
        b = np.abs(fits["recorded+simulated"][2])
        gain, se = float(np.mean(a - b)), float(np.std(a - b, ddof=1) / np.sqrt(a.size))
        variants["recorded+simulated"]["gain_mm"] = gain
        variants["recorded+simulated"]["gain_se_mm"] = se
        if gain > 2 * se:
            chosen = "recorded+simulated"
            why = (
                f"simulated data from the extended plant lowers the held-out mean |error| "
                f"by {gain:.4f} mm (> 2 × {se:.4f} mm)"
            )
        else:
            why = (
                f"simulated data does not measurably help on held-out recorded runs "
                f"(gain {gain:+.4f} mm, 2 × se {2 * se:.4f} mm)"
            )
    res, data, err = fits[chosen]
    metrics: dict[str, Any] = {
        "test": errors(err + held.y, held.y),
        "uncompensated": errors(held.u_mm, held.y),
    }
    plant_err, why_none = None, ""
    combined_err, combined = None, None
    if extended is not None and kind != "gru":
        try:
            fitted = plant_on_runs(recorded, train.run_key, seed, axis)
        except ValueError as exc:  # e.g. too few moving steps in the training runs
            why_none = f"the analysis of the training runs failed: {exc}"
        else:
            plant_err = oracle_predictions(held, fitted) - held.y
            metrics["extended_plant"] = errors(plant_err + held.y, held.y)
            if kind in ("auto", PLANT_GRU) and axis == "translation":
                combined_err, combined = train_residual(
                    train,
                    held,
                    fitted,
                    config.model_copy(update=RESIDUAL),
                    seed + 1,
                    out.with_name("residual.onnx"),
                    progress,
                )
                metrics["plant_plus_learned"] = combined["held_out"]
    chosen_kind, kind_why = choose_kind(
        err, plant_err, kind, why_none, combined_err, AXIS_UNITS[axis]
    )
    if oracle is not None:
        metrics["noise_floor"] = errors(oracle_predictions(held, oracle), held.y)
    training = {
        "config": config.model_dump(),
        "seed": seed,
        "features": list(FEATURES),
        "displacement_column": "cmd_mm",
        "data": data.sources,
        "split": {
            "by": "run",
            "held_out_fraction": HELD_OUT_FRACTION,
            "train_steps_n": data.n,
            "test_steps_n": held.n,
            "recorded_train_steps_n": train.n,
            "test_runs_n": int(np.unique(held.run_key).size),
        },
        "metrics": metrics,
        "variant": chosen,
        "variant_reason": why,
        "final_loss": res.history[-1] if res.history else {},
        "exporter": f"torch.onnx legacy (dynamo=False), opset {OPSET}",
        "torch": torch.__version__,
        "origin": "rcs calibrate",
        **({} if axis == "translation" else {"axis": axis, "unit": AXIS_UNITS[axis]}),
    }
    model_id = export(res.model, out, domain=data.domain(), training=training)
    diff = parity(res.model, out, held.x)
    log.info(
        "candidate_trained",
        model_id=model_id,
        variant=chosen,
        test_mae_mm=metrics["test"]["mae_mm"],
    )
    return {
        "model_id": model_id,
        "path": str(out),
        "parity_max_abs": diff,
        "variants": variants,
        **training,
        # not in the GRU artefact's metadata: which kind the calibration deploys
        "kind": chosen_kind,
        "kind_reason": kind_why,
        "residual": combined,
    }
