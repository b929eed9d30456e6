"""`rcs evaluate`: every compensator on every experiment, in-process through the slave's
StepExecutor (tools/inprocess.py), one configuration also through the real daemons (`rcs loopback`
processes), against the oracle (the same inversion on the true plant).

Learned models: for the reference robot the shipped default model is used when it was trained
on the current reference plant (its metadata says so), else one is trained. For the other
plants, and for the other variants, a model is trained here on data recorded from that plant
(the "mixed" design, 7,500 steps), as the paper trained on its own robot. Training imports torch
(the `train` extra); the models are cached in the work directory.
"""

from __future__ import annotations

import functools
import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog
from tqdm import tqdm

from firmware_shims.world.plant import PlantSpec
from slave_daemon.compensation import CompensationConfig
from slave_daemon.compensation.compensators import build
from slave_daemon.compensation.onnx import DEFAULT_MODEL, OnnxModel
from slave_daemon.compensation.plant_model import plant_id
from tools.evaluation.experiments import CompSpec, Experiment, compensators, experiments
from tools.evaluation.floor import noise_floor
from tools.evaluation.metrics import summarize
from tools.inprocess import RunTrace, run_strokes

log = structlog.get_logger("evaluation")

VARIANTS = ("gru", "gru-paper", "lstm")
#: the shipped GRU: the paper's 2 × 16 GRU, batch 24 and head, predicting the step's error
#: (residual) with a faster learning rate and more epochs (docs/compensation.md has the
#: measurements that chose it); `rcs train --residual --lr 3e-3 --epochs 50`
SHIPPED_GRU = {"residual": True, "lr": 3e-3, "epochs_n": 50}


@dataclass
class Options:
    runs_n: int = 20
    seed: int = 0
    variants: tuple[str, ...] = VARIANTS
    experiments: tuple[str, ...] = ("in_silico_s1.0", "in_silico_s1.5", "in_rcs")
    work_dir: Path | None = None
    per_value_n: int = 1500  # training data per step value for models trained here
    epochs_scale: float = 1.0  # < 1 for quick runs (tests): scales every variant's epochs
    loopback_runs_n: int = 1  # runs through the real daemons (0: none)
    window: int = 1  # their link window (2: one step of look-ahead)
    progress: bool = True
    max_correction_mm: float = 2.0
    models: dict[str, str] = field(default_factory=dict)  # "exp:variant" → given artefact


def variant_config(variant: str, epochs_scale: float):
    from tools.training.models import PAPER_CONFIGS

    base = PAPER_CONFIGS["lstm" if variant.startswith("lstm") else "gru"]
    if variant == "gru":  # the shipped configuration; "gru-paper" is the paper's exactly
        base = base.model_copy(update=SHIPPED_GRU)
    return base.model_copy(update={"epochs_n": max(1, round(base.epochs_n * epochs_scale))})


def _usable(path: Path, plant: PlantSpec, config) -> bool:
    try:
        t = OnnxModel(path).training
    except ValueError:
        return False
    return t.get("plant_id") == plant_id(plant) and t.get("config") == config.model_dump()


def prepare_model(exp: Experiment, variant: str, opts: Options, work: Path) -> tuple[Path, str]:
    """The artefact for (experiment, variant) and where it came from."""
    key = f"{exp.name}:{variant}"
    if key in opts.models:
        return Path(opts.models[key]), "given"
    config = variant_config(variant, opts.epochs_scale)
    if exp.name == "in_rcs" and variant == "gru" and _usable(DEFAULT_MODEL, exp.plant, config):
        return DEFAULT_MODEL, "shipped default"
    path = work / f"{exp.name}-{variant}.onnx"
    if path.is_file() and _usable(path, exp.plant, config):
        return path, "cached"
    from tools.training.fit import train_and_export
    from tools.training.record import record

    data = work / f"{exp.name}-steps.csv"
    if not data.is_file():
        record(
            exp.plant,
            data,
            per_value_n=opts.per_value_n,
            seed=opts.seed + 1,
            progress=opts.progress,
        )
    train_and_export(
        [data], path, config, seed=opts.seed, oracle_plant=exp.plant, progress=opts.progress
    )
    return path, "trained here"


def _config(spec: CompSpec, model: Path | None, opts: Options) -> CompensationConfig:
    if spec.kind == "model":
        return CompensationConfig(
            kind="model",
            plant_file="(the true plant)",
            feedback=spec.feedback,
            max_correction_mm=opts.max_correction_mm,
        )
    return CompensationConfig(
        kind=spec.kind,
        feedback=spec.feedback,
        model_file=str(model) if model else None,
        max_correction_mm=opts.max_correction_mm,
    )


def run_experiment(
    exp: Experiment, opts: Options, work: Path, bar: tqdm
) -> tuple[dict[str, Any], dict[str, list[RunTrace]]]:
    models: dict[str, dict[str, str]] = {}
    paths: dict[str, Path] = {}
    for v in opts.variants:
        path, origin = prepare_model(exp, v, opts, work)
        paths[v] = path
        m = OnnxModel(path)
        models[v] = {
            "path": str(path),
            "model_id": m.model_id,
            "origin": origin,
            "test_mae_mm": m.training.get("metrics", {}).get("test", {}).get("mae_mm"),
            "noise_floor_mae_mm": m.training.get("metrics", {})
            .get("noise_floor", {})
            .get("mae_mm"),
        }
    strokes = exp.strokes(opts.runs_n, opts.seed)
    rows: dict[str, Any] = {}
    traces: dict[str, list[RunTrace]] = {}
    specs = compensators(list(opts.variants))
    for spec in specs:
        config = _config(spec, paths.get(spec.model or ""), opts)
        plant = exp.plant if spec.kind == "model" else None
        tr = run_strokes(
            exp.plant,
            functools.partial(build, config, plant=plant),
            strokes,
            seed=opts.seed * 1000 + 17,
            progress=bar.update,
        )
        traces[spec.name] = tr
        rows[spec.name] = {
            "kind": spec.kind,
            "feedback": spec.feedback,
            "model": spec.model,
            **summarize(tr),
        }
    # the noise floor (with and without the trim: it bounds the end-of-stroke error)
    floors = {
        fb: noise_floor(
            exp.plant,
            strokes,
            feedback=fb,
            seed=opts.seed,
            max_correction_mm=opts.max_correction_mm,
        )
        for fb in {spec.feedback for spec in specs}
    }
    for spec in specs:  # how far from what is achievable under this plant's noise
        r, o = rows[spec.name], rows[spec.oracle_name]
        r["vs_oracle_step_max"] = r["step_error_max_mm"] / max(o["step_error_max_mm"], 1e-12)
        fl = floors[spec.feedback]
        r["vs_floor_step_max"] = r["step_error_max_mm"] / max(fl["step_max_mm"], 1e-12)
        r["vs_floor_end_max"] = r["end_error_max_mm"] / max(fl["end_max_mm"], 1e-12)
    return {
        "title": exp.title,
        "plant": exp.plant_label,
        "plant_id": plant_id(exp.plant),
        "paper": exp.paper,
        "figure": exp.figure,
        "models": models,
        "compensators": rows,
        "noise_floor": {"feedback" if fb else "no_feedback": f for fb, f in floors.items()},
        "path": "in-process StepExecutor + SimDrive",
    }, traces


def run_loopback_check(exp: Experiment, opts: Options, work: Path) -> dict[str, Any]:
    """One configuration through the real daemons: `rcs loopback` processes, the slave with
    the shipped default model, inverse + feedback, against the reference robot, at the link
    window `opts.window` (the only part of the evaluation the link can change)."""
    from protocol.steplog import read_steplog
    from tools.inprocess import RunTrace
    from tools.loopback import LoopbackRun, run_loopback

    out: dict[str, Any] = {
        "experiment": exp.name,
        "compensator": "inverse-gru+fb",
        "model": str(DEFAULT_MODEL),
        "window": opts.window,
        "runs": [],
    }
    plant_file = work / "loopback-plant.json"
    exp.plant.dump(plant_file)
    traces = []
    for i in range(opts.loopback_runs_n):
        spec = LoopbackRun(
            profile="varying",
            distance_mm=120.0,
            steps_mm=(3.0, 5.0),
            velocity_mm_s=10.0,
            runs=1,
            seed=opts.seed + i,
            time_scale=20.0,
            plant_file=str(plant_file),
            slave_set=[
                "compensation.kind=inverse",
                "compensation.feedback=true",
                f"compensation.max_correction_mm={opts.max_correction_mm}",
            ],
            master_set=[f"link.window={opts.window}"],
        )
        res = run_loopback(spec, work / f"loopback-{i}.csv")
        cols = read_steplog(res.step_log)
        ok = np.ones(len(cols["run"]), dtype=bool)
        if "status" in cols:
            ok = np.array([str(s) in ("DONE", "0", "0.0", "done") for s in cols["status"]])
        target = cols["target_mm"] if "target_mm" in cols else cols["master_mm"]
        traces.append(
            RunTrace(
                cols["cmd_mm"][ok],
                cols["master_v_mm_s"][ok],
                cols["sent_mm"][ok],
                cols["slave_before_mm"][ok],
                cols["slave_after_mm"][ok],
                np.asarray(target)[ok],
                cols["t_s"][ok],
                float(cols["slave_before_mm"][0]),
            )
        )
        out["runs"].append(
            {"step_log": str(res.step_log), "exit_codes": res.exit_codes, "steps_n": int(ok.sum())}
        )
    out.update(summarize(traces))
    return out


def evaluate(opts: Options, reference: PlantSpec | None = None) -> tuple[dict[str, Any], dict]:
    """Returns (figures for --json, traces per experiment for the plots)."""
    tmp = None
    if opts.work_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="rcs-evaluate-")
        work = Path(tmp.name)
    else:
        work = Path(opts.work_dir)
        work.mkdir(parents=True, exist_ok=True)
    exps = [e for e in experiments(reference) if e.name in opts.experiments]
    total = len(exps) * len(compensators(list(opts.variants))) * opts.runs_n
    result: dict[str, Any] = {"runs_n": opts.runs_n, "seed": opts.seed, "experiments": {}}
    all_traces: dict[str, dict[str, list[RunTrace]]] = {}
    try:
        with tqdm(total=total, desc="evaluate", unit="run", disable=not opts.progress) as bar:
            for exp in exps:
                result["experiments"][exp.name], all_traces[exp.name] = run_experiment(
                    exp, opts, work, bar
                )
        rcs = next((e for e in exps if e.name == "in_rcs"), None)
        if rcs is not None and opts.loopback_runs_n > 0:
            try:
                result["loopback"] = run_loopback_check(rcs, opts, work)
            except Exception as exc:  # report it; the in-process figures stand on their own
                log.error("loopback_failed", error=str(exc))
                result["loopback"] = {"error": f"{type(exc).__name__}: {exc}"}
        result["targets"] = targets(result)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return result, all_traces


def targets(result: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets on the reference robot (in-RCS), reported, never asserted."""
    exp = result["experiments"].get("in_rcs")
    if exp is None:
        return {}
    rows = exp["compensators"]
    out = {}
    for name in ("paper-gru", "inverse-gru", "paper-gru+fb", "inverse-gru+fb"):
        if name not in rows:
            continue
        r = rows[name]
        out[name] = {
            "step_error_max_mm": r["step_error_max_mm"],
            "at_or_below_paper_0.04": r["step_error_max_mm"] <= 0.04,
            "vs_oracle_step_max": r["vs_oracle_step_max"],
            "within_1.2x_oracle": r["vs_oracle_step_max"] <= 1.2,
            "vs_floor_step_max": r["vs_floor_step_max"],
            "vs_floor_end_max": r["vs_floor_end_max"],
            "end_error_max_mm": r["end_error_max_mm"],
            **({"end_below_0.05": r["end_error_max_mm"] < 0.05} if name.endswith("+fb") else {}),
        }
    return out


def dump_json(result: dict[str, Any], path: str | Path) -> None:
    Path(path).write_text(json.dumps(result, indent=2, default=float) + "\n", encoding="utf-8")
