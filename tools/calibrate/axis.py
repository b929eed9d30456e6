"""`rcs calibrate --axis rotation`: the calibration of the rotation, in degrees, through a
running slave — the translation's stages (pipeline.py) on the other axis.

    1 excitation   the translation's design (design.py) scaled to the rotation by `DEG_PER_MM`
                   (steps of 0.12–60°, 6–180 °/s), its directions planned over `SPAN_DEG` (two
                   pulley revolutions of a 1:1 belt, so that an error cyclic per revolution
                   shows); each run a master session, uncompensated, after an unrecorded
                   take-up twist in its direction
    2 record       the runs as the rotation rows of a step log (`axis` "rotation")
    3 analyse      `rcs analyze --axis rotation` on them, in degrees (its search ranges follow
                   the log and the rotation's bounds): the rotation section
    4 candidate    the translation's training (train.py `train_candidate`) on the rotation
                   rows: a GRU (the paper's model, its scaling fitted on the degrees) on 70 %
                   of the runs against the inversion of the section the analysis fits on
                   the same runs, judged on the other 30 %; the lower held-out mean |error|
                   wins: the GRU (an ONNX artefact, kind "inverse" on the slave) or that
                   section's inversion (kind "model", the section fitted on all the runs). No
                   simulated data and no plant + learned residual: the translation's alone
    5 validate     the translation's in-RCS strokes scaled the same way (720° in 18–30° twists
                   at 30–96 °/s, both directions), held out from the excitation, on the slave
                   with the current rotation model and with the candidate; in loopback also on
                   twins meeting the same noise: current, candidate and the oracle (the true
                   plant's rotation section inverted)
    6 deploy       the translation's acceptance (`acceptable`); `ModelCommand(axis=ROTATION)`
    7 cross-axis   the same strokes with and without the translation moving at every step
                   (combined steps): whether one axis's motion changes the other's error (in
                   loopback on two twins of the active model, the same noise)
    8 report       markdown (REPORT_DIR/rotation.md)

Every figure's `_mm` key holds degrees (the axis's machine unit, as in the step log); the
result says so (`unit`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from firmware_shims.drive.azd_kd.units import AxisUnits
from firmware_shims.world.plant import load_plant
from protocol.messages import AckStatus, Axis, ModelAction, StepAck, StepMode
from tools.calibrate.design import Design, Director, Limits, excitation
from tools.calibrate.pipeline import (
    METRIC_OF_KIND,
    ORACLE,
    CalibrationError,
    Options,
    Twins,
    _stage,
    acceptable,
    analyse,
    calibrate_loopback,
    metrics_block,
    paired_better,
)
from tools.calibrate.runs import END_CLEARANCE_MM, _compensation_off, per_run, validation_strokes
from tools.client import AdminLink, ClientError, ScriptedMaster, Target
from tools.inprocess import RunTrace, Stroke, TraceRecorder, ack_values, write_traces

ROTATION = Axis.ROTATION
#: the translation's design and validation in degrees: 1 mm of the master's is 6° of twist
DEG_PER_MM = 6.0
SPAN_DEG = 720.0
#: the unrecorded twist that starts each run: more than the play of any belt made up here (3°)
TAKE_UP_DEG = 5.0
TAKE_UP_V_DEG_S = 10.0
#: the AZD-KD's motor step on a 1:1 belt (360° a turn at 1000 steps): the loopback's read-back
#: grid, which the floor rounds to
ROTATION_STEP_DEG = AxisUnits(lead_mu=360.0).mu_per_step
#: the validation's sets, as the summary names them
NAMES = {"before": "current", "after": "candidate", "oracle": "oracle"}
#: the translation's part of each combined step in the cross-axis check (back and forth)
CROSS_MM = 2.0
CROSS_V_MM_S = 10.0


def rotation_design(steps_n: int, seed: int) -> Design:
    """The translation's excitation (120 mm between the limits, 10 mm and 30 mm/s at most)
    in degrees, centred on where the rotation is (0)."""
    k = DEG_PER_MM
    # no speed probe: the rotation's runs are played as designed (no speed plan from it)
    mm = excitation(steps_n, Limits(0.0, SPAN_DEG / k, 10.0, 30.0), seed, probe_speeds=False)
    steps = [replace(s, size_mm=s.size_mm * k, v_mm_s=s.v_mm_s * k) for s in mm.steps]
    return Design(steps, Limits(-SPAN_DEG / 2, SPAN_DEG / 2, 10.0 * k, 30.0 * k), seed)


def excitation_runs(design: Design) -> list[tuple[Stroke, list[float]]]:
    """The design as runs (a stroke and each step's dwell), directions planned on the nominal
    rotation: it has no soft limit near (±3600°), so a run's turn need not be measured."""
    director = Director(design.limits, 0.0)
    at = 0.0
    runs: list[tuple[list[float], list[float], list[float]]] = []
    for asked in design.steps:
        delta, new_run = director.direction(asked, at)
        if new_run or not runs:
            runs.append(([], [], []))
        if delta:
            steps, speeds, dwells = runs[-1]
            steps.append(delta)
            speeds.append(math.copysign(asked.v_mm_s, delta))
            dwells.append(asked.dwell_s)
            at += delta
    return [(Stroke(0.0, s, v, StepMode.VARYING), d) for s, v, d in runs if s]


def rotation_strokes(runs_n: int, seed: int) -> list[Stroke]:
    """The translation's validation strokes (`validation_strokes`) in degrees: 720° each, odd
    runs back."""
    k = DEG_PER_MM
    mm = validation_strokes(runs_n, seed, 0.0, SPAN_DEG / k + 2 * END_CLEARANCE_MM)
    return [
        Stroke(s.start_mm * k, [x * k for x in s.steps_mm], [v * k for v in s.v_mm_s], s.mode)
        for s in mm
    ]


def paired(current: list[RunTrace], candidate: list[RunTrace]) -> dict[str, Any]:
    """The candidate against the current per run on the same strokes: the worst step, the end."""
    a, b = per_run(current), per_run(candidate)
    return {
        "step_max": paired_better(a["step_max_mm"], b["step_max_mm"]),
        "end": paired_better(a["end_mm"], b["end_mm"]),
    }


def train_rotation(steplog: Path, extended: Any, opts: Options) -> dict[str, Any]:
    """Stage 4: the translation's `train_candidate` on the step log's rotation rows, the GRU's
    artefact in WORK/candidate-rotation.onnx; `extended` (the analysis' plant file) only says
    that a section was found, the one compared is fitted on the training runs. In loopback the
    true plant's rotation section gives the held-out noise floor."""
    from tools.calibrate.train import train_candidate

    oracle = opts.oracle_plant.axis("rotation") if opts.oracle_plant else None
    try:
        return train_candidate(
            steplog,
            opts.work / "candidate-rotation.onnx",
            opts.work,
            extended=extended,
            sim_steps_n=0,
            epochs_n=opts.epochs_n,
            seed=opts.seed,
            oracle=oracle,
            progress=opts.progress,
            kind=opts.kind,
            axis="rotation",
        )
    except ValueError as exc:
        raise CalibrationError(f"rotation training: {exc}") from exc


def kind_choice(training: dict[str, Any], asked: str = "auto") -> dict[str, Any]:
    """Which candidate won on the held-out rotation runs, and by how much (degrees); `asked`:
    the kind asked for (`--kind gru` trains no plant to compare with)."""
    metrics = training["metrics"]
    gru = metrics["test"]["mae_mm"]
    plant = metrics.get("extended_plant", {}).get("mae_mm")
    kind = training["kind"]
    out: dict[str, Any] = {"kind": kind, "gru_mae_deg": gru, "plant_mae_deg": plant}
    names = {"gru": "the GRU", "plant": "the plant inversion"}
    if plant is None:
        why = "not compared" if asked == kind else training["kind_reason"]
        out["text"] = f"{names[kind]} ({'asked for, ' if asked == kind else ''}{why})"
        return out
    won, lost = (gru, plant) if kind == "gru" else (plant, gru)
    out["margin_deg"] = lost - won
    figures = f"mean |error| GRU {gru:.4f} deg, plant inversion {plant:.4f} deg"
    if lost < won:  # forced (`--kind`)
        out["text"] = f"{names[kind]}, asked for ({figures}: {won - lost:.4f} deg worse)"
    else:
        share = f" ({(lost - won) / lost:.0%})" if lost > 0 else ""
        out["text"] = (
            f"{names[kind]} won on the held-out runs ({figures}: {lost - won:.4f} deg{share} lower)"
        )
    return out


def _done(ack: StepAck, what: str) -> StepAck:
    if ack.status is not AckStatus.DONE:
        raise ClientError(f"rotation {what} {ack.status.name}: {ack.reason.name} {ack.detail}")
    return ack


async def play(
    target: Target,
    strokes: Sequence[Stroke],
    *,
    uncompensated: bool = False,
    dwells: Sequence[Sequence[float]] | None = None,
    time_scale: float = 1.0,
    cross_mm: float = 0.0,
    progress: Callable[[int], None] | None = None,
) -> list[RunTrace]:
    """Each stroke's rotation steps from where the rotation is, in a master session of its own
    after an unrecorded take-up twist in its direction (a session before it, so the run's
    window starts fresh); every run the same number of moves, so twins meet the same noise.
    `cross_mm`: each step is a combined one, the translation moving that far, back and forth."""
    traces: list[RunTrace] = []
    for r, st in enumerate(strokes):
        sign = math.copysign(1.0, st.steps_mm[0])
        if uncompensated:
            await _compensation_off(target)
        async with ScriptedMaster(target) as master:
            aim = master.rotation_commanded_deg + sign * TAKE_UP_DEG
            take = master.step(
                sign * TAKE_UP_DEG, sign * TAKE_UP_V_DEG_S, aim, StepMode.VARYING, axis=ROTATION
            )
            _done(await take, "take-up")
        if uncompensated:
            await _compensation_off(target)
        async with ScriptedMaster(target) as master:
            hello = master.hello
            assert hello is not None
            mid_mm = 0.5 * (hello.translation_min_mm + hello.translation_max_mm)
            away = 1.0 if master.commanded_mm <= mid_mm else -1.0
            rec = TraceRecorder(len(st.steps_mm))
            base = tgt = master.rotation_deg
            t0 = time.monotonic()
            try:
                for i, (cmd, v) in enumerate(zip(st.steps_mm, st.v_mm_s, strict=True)):
                    tgt += cmd
                    t_s = (time.monotonic() - t0) * time_scale
                    if cross_mm:
                        d_mm = away * cross_mm * (1.0 if i % 2 == 0 else -1.0)
                        move = await master.move(d_mm, math.copysign(CROSS_V_MM_S, d_mm), cmd, v)
                        ack = move.part(ROTATION)
                    else:
                        aim = master.rotation_commanded_deg + cmd
                        ack = await master.step(cmd, v, aim, StepMode.VARYING, axis=ROTATION)
                    rec.step(i, **ack_values(_done(ack, f"step {i}"), cmd, v, tgt), t_s=t_s)
                    if dwells and dwells[r][i]:
                        await asyncio.sleep(dwells[r][i] / time_scale)
            except (asyncio.CancelledError, KeyboardInterrupt):  # Ctrl-C halts the robot
                await master.stop("rcs calibrate interrupted")
                raise
        traces.append(rec.trace(base))
        if progress:
            progress(1)
    return traces


async def _admin(target: Target, action: ModelAction, model_id: str = "") -> Any:
    async with AdminLink(target) as admin:
        ack = await admin.command(action, model_id, ROTATION)
    if not ack.ok:
        raise CalibrationError(f"rotation {action.name.lower()} refused: {ack.detail}")
    return ack


async def _upload(target: Target, data: bytes, model_id: str, meta: dict[str, Any]) -> None:
    async with AdminLink(target) as admin:
        ack = await admin.upload(data, model_id, meta)
    if not ack.ok or not ack.stored:
        raise CalibrationError(f"upload of rotation model {model_id} refused: {ack.detail}")


def rotation_floor(plant: Any, strokes: list[Stroke], seed: int) -> dict[str, Any]:
    """The noise floor of the strokes on the rotation section `plant` (its noise and the
    drive's 0.36° step alone; tools/evaluation/floor.py, unit-generic), with the rotation's
    configured trim (`[compensation.rotation] feedback`, off by default)."""
    from slave_daemon.compensation import RotationCompensationConfig
    from tools.evaluation.floor import noise_floor

    cfg = RotationCompensationConfig()
    return noise_floor(
        plant,
        strokes,
        step_mm=ROTATION_STEP_DEG,
        seed=seed,
        feedback=cfg.feedback,
        max_correction_mm=cfg.max_correction_deg,
    )


def cross_axis(without: list[RunTrace], with_: list[RunTrace]) -> dict[str, Any]:
    """Is the rotation's per-step error different with the translation moving? Per run on the
    same strokes (mean |error| per step), beyond run-to-run noise. On independent noise such a
    test at 2 standard errors finds an effect now and then where there is none (one belt of
    four in the bench did, −0.019 ± 0.007°): in loopback the two sets run on twins, where the
    simulated robot has none and the difference is exactly 0."""
    import numpy as np

    def mean_abs(traces: list[RunTrace]) -> list[float]:
        return [float(np.mean(np.abs(t.step_error_mm))) for t in traces]

    test = paired_better(mean_abs(without), mean_abs(with_))
    found = test["better"] or test["worse"]
    figure = (
        f"mean |rotation error| per step {0.0 - test['gain_mm']:+.4f} ± {test['se_mm']:.4f} deg "
        f"with the translation moving ({CROSS_MM:g} mm a step)"
    )
    return {
        "without": metrics_block(without),
        "with_translation": metrics_block(with_),
        "difference_deg": -test["gain_mm"],
        "se_deg": test["se_mm"],
        "found": found,
        "text": ("cross-axis effect found: " if found else "no cross-axis effect found: ") + figure,
    }


def _with_and_without(
    target: Target,
    twins: Twins | None,
    strokes: list[Stroke],
    model_id: str,
    artefact: Path | None,
) -> tuple[list[RunTrace], list[RunTrace]]:
    """The strokes without and with the translation moving: in loopback on two twins running
    the active rotation model, so that the rotation meets the same noise step for step (its
    drive's draws do not depend on the other axis) and a difference is the other axis's;
    on a real robot one after the other on it."""
    if twins is None:
        return (
            asyncio.run(play(target, strokes)),
            asyncio.run(play(target, strokes, cross_mm=CROSS_MM)),
        )
    out = []
    for name, cross in (("rotation-only", 0.0), ("combined", CROSS_MM)):
        with twins.slave(name, model_id, artefact) as twin:
            out.append(asyncio.run(play(twin, strokes, cross_mm=cross)))
    return out[0], out[1]


@contextlib.contextmanager
def _rollback_on_error(target: Target) -> Iterator[None]:
    """An unvalidated candidate never stays active."""
    try:
        yield
    except BaseException:
        with contextlib.suppress(Exception):
            asyncio.run(_admin(target, ModelAction.ROLLBACK))
        raise


def calibrate_rotation(target: Target, opts: Options, *, cross_runs_n: int = 4) -> dict[str, Any]:
    """Stages 1–8 on the rotation; returns the result (`rcs calibrate --axis rotation --json`).
    `opts.twins` (loopback) must be the rotation's (`Twins(..., axis="rotation")`)."""
    from tools.commands.model import _artefact

    work = opts.work
    work.mkdir(parents=True, exist_ok=True)
    query = asyncio.run(_admin(target, ModelAction.QUERY))
    listing = json.loads(query.detail_json or "{}")
    if listing.get("store") is None and "models" not in listing:
        raise CalibrationError(
            "the slave has no usable model store (set compensation.store_dir in its "
            f"configuration){': ' + query.detail if query.detail else ''}"
        )
    before_stored = "" if listing.get("source", "configured") == "configured" else listing["source"]
    design = rotation_design(opts.steps_n, opts.seed)
    runs = excitation_runs(design)
    result: dict[str, Any] = {
        "axis": "rotation",
        "unit": "deg",
        "design": design.summary(),
        "active_model_id_before": query.active_model_id,
        "stages_s": opts.stages_s,
    }
    steplog = work / "excitation.csv"
    traces: list[RunTrace] = []
    with _stage(opts, "excitation"):
        try:
            traces = asyncio.run(
                play(
                    target,
                    [s for s, _ in runs],
                    uncompensated=True,
                    dwells=[d for _, d in runs],
                    time_scale=opts.time_scale,
                )
            )
        finally:
            write_traces(steplog, traces, ROTATION)
    result.update(
        steps_recorded=sum(len(t.cmd_mm) for t in traces),
        runs_recorded=len(traces),
        steplog=str(steplog),
    )
    with _stage(opts, "analysis"):
        analysis = analyse(steplog, work, opts, axis="rotation")
    result["effects"], result["analysis"] = analysis["effects"], analysis
    if not analysis.get("plant"):
        raise CalibrationError(analysis.get("error") or "the analysis wrote no plant file")
    with _stage(opts, "training"):
        training = train_rotation(steplog, load_plant(analysis["plant"]), opts)
    if training["kind"] == "gru":
        candidate = Path(training["path"])
        data, model_id = _artefact(candidate, "rotation")
    else:
        data, model_id = _artefact(Path(analysis["plant"]), "rotation")
        candidate = work / "candidate-rotation.plant"
        candidate.write_bytes(data)
    training["model_id"] = model_id
    result["model_id"] = model_id
    result["training"] = {k: v for k, v in training.items() if k != "data"}
    result["choice"] = kind_choice(training, opts.kind)
    strokes = rotation_strokes(opts.validation_runs_n, opts.seed + 11)
    sets: dict[str, list[RunTrace]] = {}
    with _stage(opts, "validation"):
        sets["before"] = asyncio.run(play(target, strokes))
        meta = {
            "label": "rcs calibrate --axis rotation",
            "axis": "rotation",
            "kind": training["kind"],
            "variant": training["variant"] if training["kind"] == "gru" else "",
            "test_mae_mm": training["metrics"][METRIC_OF_KIND[training["kind"]]]["mae_mm"],
            "steps_recorded": result["steps_recorded"],
            "trained_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        asyncio.run(_upload(target, data, model_id, meta))
        asyncio.run(_admin(target, ModelAction.ACTIVATE, model_id))
        with _rollback_on_error(target):
            sets["after"] = asyncio.run(play(target, strokes))
            if opts.twins is not None:
                for name, which in (("before", before_stored), ("after", model_id)):
                    art = candidate if which == model_id else None
                    with opts.twins.slave(name, which, art) as twin:
                        sets[f"same_noise_{name}"] = asyncio.run(play(twin, strokes))
                with opts.twins.slave("oracle", ORACLE) as twin:
                    sets["same_noise_oracle"] = asyncio.run(play(twin, strokes))
    for name, tr in sets.items():
        result[name] = metrics_block(tr)
        write_traces(work / f"validation-{name}.csv", tr, ROTATION)
    tests = paired(sets["before"], sets["after"])
    result["acceptance"], result["accepted"] = tests, acceptable(tests)
    result["oracle"] = None
    if opts.twins is not None:
        result["same_noise"] = {k: result.pop(f"same_noise_{k}") for k in NAMES}
        result["oracle"] = result["same_noise"]["oracle"]
        result["versus_oracle"] = paired(sets["same_noise_oracle"], sets["same_noise_after"])
    plant = opts.oracle_plant or load_plant(analysis["plant"])
    result["floor"] = rotation_floor(plant.axis("rotation"), strokes, opts.seed)
    result["floor"]["source"] = "true plant" if opts.oracle_plant else "extended plant"
    with _stage(opts, "deploy"):
        deploy = opts.deploy == "force" or (result["accepted"] and opts.deploy == "auto")
        ack = asyncio.run(_admin(target, ModelAction.QUERY if deploy else ModelAction.ROLLBACK))
    result["deployed"] = deploy
    result["active_model_id_after"] = ack.active_model_id
    result["previous_model_id"] = ack.previous_model_id
    if cross_runs_n:
        with _stage(opts, "cross-axis"):
            active = model_id if deploy else before_stored
            result["cross_axis"] = cross_axis(
                *_with_and_without(
                    target,
                    opts.twins,
                    strokes[:cross_runs_n],
                    active,
                    candidate if deploy else None,
                )
            )
            result["cross_axis"]["same_noise"] = opts.twins is not None
    if opts.report_dir is not None:
        result["report"] = str(write_rotation_report(result, opts.report_dir))
    result["total_s"] = round(sum(opts.stages_s.values()), 2)
    return result


def summary_lines(result: dict[str, Any]) -> list[str]:
    """What `rcs calibrate --axis rotation` prints (and its report holds), in degrees."""
    from tools.evaluation.floor import ratio_to_floor

    floor = result.get("floor")

    def block(blocks: dict[str, Any], keys: tuple[str, ...], indent: str) -> list[str]:
        out = []
        for key in keys:
            m = blocks.get(key)
            if m:
                r = ratio_to_floor(m, floor) if floor else None
                beside = f"  ({r['step_max']:.2f}× / {r['end_max']:.2f}× the floor)" if r else ""
                out.append(
                    f"{indent}{NAMES[key]:<9} per-step max {m['step_max_mm']:.3f} deg  median "
                    f"{m['step_median_mm']:.3f} deg  end-of-stroke max {m['end_max_mm']:.3f} deg"
                    + beside
                )
        return out

    lines = [
        f"rotation: recorded {result['steps_recorded']} steps; effects: "
        + (", ".join(e["name"] for e in result["effects"]) or "none"),
        *block(result, ("before", "after"), "  "),
    ]
    if result.get("same_noise"):
        lines.append("  on twin robots meeting the same noise:")
        lines += block(result["same_noise"], ("before", "after", "oracle"), "  ")
    if floor:
        lines.append(
            f"  noise floor ({floor['source']}: its noise and the {floor['step_mm']:.2f} deg "
            f"drive step alone) per-step max {floor['step_max_mm']:.3f} deg  end-of-stroke max "
            f"{floor['end_max_mm']:.3f} deg"
        )
    if result.get("cross_axis"):
        lines.append(f"  {result['cross_axis']['text']}")
    if result.get("choice"):
        lines.append(f"  candidate: {result['choice']['text']}")
    lines.append(
        f"rotation candidate {result['model_id']}: "
        f"{'accepted' if result['accepted'] else 'refused'}; active rotation model "
        f"{result['active_model_id_after'] or '(configured)'}"
        f"{'' if result['deployed'] else ' (not deployed)'}"
    )
    lines.append(
        "  time per stage: " + ", ".join(f"{k} {v:.1f} s" for k, v in result["stages_s"].items())
    )
    return lines


def write_rotation_report(result: dict[str, Any], out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "rotation.md"
    analysis = result["analysis"].get("report", "")
    text = (
        "# rcs calibrate --axis rotation\n\nEvery figure in degrees.\n\n```\n"
        + "\n".join(summary_lines(result))
        + f"\n```\n\nThe analysis: {analysis}\n"
    )
    path.write_text(text, encoding="utf-8")
    return path


def calibrate_rotation_loopback(
    plant_file: Path, opts: Options, *, store_dir: Path | None = None
) -> dict[str, Any]:
    """A slave on `plant_file` (which needs a rotation section) and its rotation calibrated;
    the validation repeated on twins of it, one with the oracle (`calibrate_loopback`)."""
    _with_rotation(plant_file)
    return calibrate_loopback(plant_file, opts, store_dir=store_dir, axis="rotation")


def _with_rotation(plant_file: Path) -> Any:
    plant = load_plant(plant_file)
    if plant.rotation is None:
        raise CalibrationError(
            f"{plant_file} has no rotation section: its rotation is ideal, nothing to calibrate "
            "(e.g. --plant firmware_shims/world/plant/belt_rotation.json)"
        )
    return plant


def by_axis(
    axis: str,
    opts: Options,
    translation: Callable[[Options], dict[str, Any]],
    where: Path | Target,
) -> dict[str, Any]:
    """`rcs calibrate --axis AXIS` on `where` (a plant file: loopback; a target: a running
    slave): the translation's calibration as it is, the rotation's, or both one after the
    other (the rotation's work in WORK/rotation, into the same model store)."""
    if axis == "translation":
        return translation(opts)
    if isinstance(where, Path):
        _with_rotation(where)  # refused before the translation's minutes, not after

    def rotation(o: Options) -> dict[str, Any]:
        if isinstance(where, Path):
            return calibrate_rotation_loopback(where, o, store_dir=opts.work / "store")
        return calibrate_rotation(where, o)

    if axis == "rotation":
        return rotation(opts)
    first = translation(opts)
    second = replace(opts, work=opts.work / "rotation", stages_s={}, twins=None)
    return {"translation": first, "rotation": rotation(second)}


def print_by_axis(result: dict[str, Any], print_translation: Callable[[dict], int]) -> int:
    """The summary of `by_axis`'s result: the rotation's in degrees."""
    if "rotation" in result and "translation" in result:
        print_translation(result["translation"])
        result = result["rotation"]
    print("\n".join(summary_lines(result)))
    if result.get("report"):
        print(f"  report: {result['report']}")
    return 0
