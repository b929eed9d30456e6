"""`rcs calibrate`: the whole adaptation against a running slave, stage by stage.

    1 excitation   the design (design.py) played as a scripted master, a master session a
                   stroke (the slave's command starts again where the carriage is), each
                   uncompensated; a speed probe first, and slower steps where it finds the
                   drive's speed capped
    2 record       the step log of it (plus what the design asked for)
    3 analyse      `rcs analyze` on it: the extended plant and its report
    4 train        the candidate GRU on the recorded runs (train.py), with simulated data from
                   the extended plant where that measurably helps; the candidate is that GRU
                   or the extended plant itself (inverted by the slave, kind "model"),
                   whichever predicts held-out recorded runs better
    5 validate     the paper's in-RCS experiment through the slave, with the current model and
                   with the candidate (uploaded to the slave's store and activated for it), and,
                   where the true plant is known (loopback), again on twins meeting the same
                   noise: the current model, the candidate and the oracle (`Twins`)
    6 deploy       the candidate stays active when it is better on the per-step or the
                   end-of-stroke error by more than run-to-run noise and not worse beyond it
                   on the other (or with --deploy); otherwise the slave rolls back to the
                   model it had
    7 report       markdown with plots (and the result, which `rcs calibrate --json` prints)

Every stage's wall time is in the result. `loopback_slave` starts a slave process whose
simulated robot is a given plant file (for `--loopback`, its twins, the benchmark and the
tests).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog
from tqdm import tqdm

from firmware_shims.drive.azd_kd.units import AxisUnits
from firmware_shims.world.plant import PlantSpec, load_plant
from protocol.messages import ModelAction
from tools.calibrate.design import Limits, excitation, speed_note
from tools.calibrate.runs import per_run, record_excitation, run_validation, validation_strokes
from tools.calibrate.train import PLANT_GRU
from tools.client import AdminLink, Target
from tools.evaluation.metrics import summarize
from tools.inprocess import RunTrace, Stroke
from tools.procs import stopping

log = structlog.get_logger("calibrate")

#: the held-out metric each candidate kind is judged by
METRIC_OF_KIND = {"gru": "test", "plant": "extended_plant", PLANT_GRU: "plant_plus_learned"}
Z_NOISE = 2.0  # "better by more than run-to-run noise": the paired gain exceeds 2 standard errors
#: the drive's step (the paper's 6 mm lead at the AZ default 1000 steps a turn): the target
#: and every read-back position are whole numbers of these
DRIVE_STEP_MM = AxisUnits().mu_per_step


class CalibrationError(RuntimeError):
    """One line for the user (the pipeline could not go on)."""


@dataclass
class Options:
    work: Path
    steps_n: int = 2000
    seed: int = 0
    epochs_n: int = 150
    sim_steps_n: int = 6000
    validation_runs_n: int = 8
    time_scale: float = 1.0  # the slave's simulated time scale (loopback); 1 on a real robot
    deploy: str = "auto"  # auto | force | never
    report_dir: Path | None = None
    #: twin robots with one noise seed, one per compensator (loopback): the before / after /
    #: oracle comparison on the same noise (see `Twins`)
    twins: Twins | None = None
    oracle_plant: PlantSpec | None = None  # the true plant, for the noise floor (loopback)
    #: validate the oracle a second time on its twin (new noise, same strokes): how far the
    #: figures of one compensator spread between validations on independent noise (the bench)
    oracle_repeat: bool = False
    #: validate, on a twin meeting the same noise, an oracle a hair off (`hair_off`): how far
    #: the figures of two compensators that agree to 0.1 µm a step drift apart by rounding alone
    oracle_hair: bool = False
    analyze_bootstrap: int = 20
    kind: str = "auto"  # the candidate: auto (chosen on held-out runs) | gru | plant
    progress: bool = True
    stages_s: dict[str, float] = field(default_factory=dict)

    @classmethod
    def for_bench(cls, args: Any, work: Path, **extra: Any) -> Options:
        """A bench robot's options from `rcs bench calibrate`'s arguments (quiet, its report
        in `work/report`); `extra` what that kind of robot adds."""
        return cls(
            work=work,
            steps_n=args.steps,
            seed=args.seed,
            validation_runs_n=args.runs,
            time_scale=args.time_scale,
            progress=False,
            report_dir=work / "report",
            **extra,
        )


def metrics_block(traces: list[RunTrace]) -> dict[str, float]:
    s = summarize(traces)
    return {
        "step_max_mm": s["step_error_max_mm"],
        "step_median_mm": s["step_error_median_mm"],
        "end_max_mm": s["end_error_max_mm"],
        "end_median_mm": s["end_error_median_mm"],
        "runs_n": s["runs_n"],
        "steps_n": s["steps_n"],
    }


def paired_better(current: list[float], candidate: list[float]) -> dict[str, Any]:
    """Is the candidate better, per run on the same strokes, by more than run-to-run noise?"""
    d = np.asarray(current) - np.asarray(candidate)
    gain = float(d.mean())
    se = float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else math.inf
    return {
        "gain_mm": gain,
        "se_mm": se,
        "better": bool(gain > 0 and gain > Z_NOISE * se),
        "worse": bool(gain < 0 and -gain > Z_NOISE * se),
    }


def acceptable(tests: dict[str, dict[str, Any]]) -> bool:
    """Better by more than run-to-run noise on the per-step or the end-of-stroke error, and
    not worse beyond it on the other: where the trim already holds the end of the stroke at
    the floor, no candidate can be better there, only not worse."""
    step, end = tests["step_max"], tests["end"]
    return (step["better"] or end["better"]) and not (step["worse"] or end["worse"])


def robot_floor(plant: PlantSpec | None, strokes: list[Stroke], seed: int) -> dict[str, Any] | None:
    """The noise floor of the validation strokes on this robot (its noise and the drive's
    step alone; tools/evaluation/floor.py), from the true plant where it is known (loopback)
    or the extended plant the analysis fitted; None without either."""
    from tools.evaluation.floor import noise_floor

    if plant is None:
        return None
    return noise_floor(plant, strokes, step_mm=DRIVE_STEP_MM, seed=seed)


@contextlib.contextmanager
def _stage(opts: Options, name: str) -> Iterator[None]:
    t0 = time.monotonic()
    print(f"[{name}] ...", file=sys.stderr, flush=True)
    try:
        yield
    finally:
        opts.stages_s[name] = round(time.monotonic() - t0, 2)
        print(f"[{name}] {opts.stages_s[name]:.1f} s", file=sys.stderr, flush=True)


def _bar(opts: Options, total: int, desc: str) -> tqdm:
    return tqdm(
        total=total,
        desc=desc,
        unit="step" if desc == "excitation" else "run",
        disable=not opts.progress,
        leave=False,
    )


async def _query(target: Target) -> tuple[Any, Any]:
    async with AdminLink(target) as admin:
        return admin.hello, await admin.command(ModelAction.QUERY)


async def _admin(target: Target, action: ModelAction, model_id: str = "") -> Any:
    async with AdminLink(target) as admin:
        ack = await admin.command(action, model_id)
    if not ack.ok:
        raise CalibrationError(f"{action.name.lower()} refused: {ack.detail}")
    return ack


async def _upload(target: Target, path: Path, model_id: str, meta: dict[str, Any]) -> None:
    async with AdminLink(target) as admin:
        ack = await admin.upload(path.read_bytes(), model_id, meta)
    if not ack.ok or not ack.stored:
        raise CalibrationError(f"upload of {model_id} refused: {ack.detail}")


def analyse(
    steplog: Path, out_dir: Path, opts: Options, axis: str = "translation"
) -> dict[str, Any]:
    """Stage 3, `rcs analyze`'s analysis of the recording's `axis` rows (OUT_DIR/analysis.json,
    the report in OUT_DIR/analysis): the effects found and the extended plant."""
    from tools.commands.analyze import analyze_steplog

    try:
        out = analyze_steplog(
            steplog,
            axis=axis,
            json_out=out_dir / "analysis.json",
            report_dir=out_dir / "analysis",
            bootstrap=opts.analyze_bootstrap,
            seed=opts.seed,
            progress=opts.progress,
        )
    except ValueError as exc:
        return {"error": f"rcs analyze: {exc}", "effects": [], "plant": None}
    found = out.model_dump(mode="json")
    kept = ("effects", "noise", "baseline", "extended", "unexplained", "unexplained_by")
    return {
        **{k: found[k] for k in kept},
        "plant": out.plant_file,
        "report": str(out_dir / "analysis" / "report.md"),
    }


def _plant_artefact(plant: PlantSpec, out: Path) -> tuple[Path, str]:
    """The extended plant as the store keeps it: its canonical JSON, named by `plant_id`."""
    from slave_daemon.compensation.plant_model import plant_id

    out.write_bytes(plant.model_dump_json().encode())
    return out, plant_id(plant)


def _validate_on_twins(
    twins: Twins,
    strokes: list[Stroke],
    before_id: str,
    model_id: str,
    candidate: Path,
    opts: Options,
    progress: Callable[[int], None],
) -> dict[str, list[RunTrace]]:
    """The same strokes on a twin each: the current model, the candidate, the oracle (and the
    oracle again on new noise, `oracle_repeat`)."""
    out: dict[str, list[RunTrace]] = {}
    for name, which in (("before", before_id), ("after", model_id), ("oracle", ORACLE)):
        with twins.slave(name, which, candidate if which == model_id else None) as twin:
            out[f"same_noise_{name}"] = asyncio.run(run_validation(twin, strokes, progress))
            if name == "oracle" and opts.oracle_repeat:
                out["oracle_repeat"] = asyncio.run(run_validation(twin, strokes, progress))
    if opts.oracle_hair:
        with twins.slave("oracle-hair", ORACLE, compensation_plant=twins.hair_off()) as twin:
            out["oracle_hair"] = asyncio.run(run_validation(twin, strokes, progress))
    return out


def quiet_logs() -> None:
    """Library log lines (the training's, the analysis') to stderr, warnings and above: stdout
    carries the summary (or a benchmark's JSON)."""
    from firmware_shims.daemon.logs import configure_logging

    configure_logging("console", "warning")


def calibrate(target: Target, opts: Options) -> dict[str, Any]:
    """Run stages 1–7; returns the result (`rcs calibrate --json`)."""
    from tools.calibrate.report import write_report

    work = opts.work
    work.mkdir(parents=True, exist_ok=True)
    hello, query = asyncio.run(_query(target))
    if hello.fault:
        raise CalibrationError("the slave has a latched fault: check the robot, then rcs reset")
    listing = json.loads(query.detail_json or "{}")
    if listing.get("store") is None and "models" not in listing:
        why = f": {query.detail}" if query.detail else ""
        raise CalibrationError(
            "the slave has no usable model store (set "
            f"compensation.store_dir in its configuration){why}"
        )
    before_id = hello.model_id
    before_stored = "" if listing.get("source", "configured") == "configured" else listing["source"]
    limits = Limits(
        hello.translation_min_mm, hello.translation_max_mm, hello.max_step_mm, hello.max_speed_mm_s
    )
    design = excitation(opts.steps_n, limits, opts.seed)
    result: dict[str, Any] = {
        "design": design.summary(),
        "active_model_id_before": before_id,
        "stages_s": opts.stages_s,
    }
    print(
        f"excitation: {design.n} steps, about {design.real_time_s() / 60:.1f} min on the "
        "real robot at these speeds",
        file=sys.stderr,
        flush=True,
    )

    # 1–2 excitation and record
    steplog = work / "excitation.csv"
    # (each run a master session of its own, uncompensated)
    with _stage(opts, "excitation"), _bar(opts, design.n, "excitation") as bar:
        rec = asyncio.run(
            record_excitation(
                target, design, steplog, time_scale=opts.time_scale, progress=bar.update
            )
        )
    result.update(
        steps_recorded=rec.steps_n,
        runs_recorded=rec.runs_n,
        take_ups_n=rec.take_ups_n,
        steplog=str(steplog),
        steps_rejected=rec.rejected_n,
        excitation_speed=rec.speed,
    )
    if rec.speed.get("cap_mm_s") is not None:
        print(speed_note(rec.speed), file=sys.stderr, flush=True)
    # 3 analysis
    with _stage(opts, "analysis"):
        analysis = analyse(steplog, work, opts)
    result["effects"] = analysis["effects"]
    result["analysis"] = analysis
    extended = load_plant(analysis["plant"]) if analysis.get("plant") else None
    # 4 training
    candidate = work / "candidate.onnx"
    with _stage(opts, "training"):
        try:
            from tools.calibrate.train import train_candidate

            training = train_candidate(
                steplog,
                candidate,
                work,
                extended=extended,
                sim_steps_n=opts.sim_steps_n,
                epochs_n=opts.epochs_n,
                seed=opts.seed,
                oracle=opts.oracle_plant,
                progress=opts.progress,
                kind=opts.kind,
            )
        except ValueError as exc:
            raise CalibrationError(f"training: {exc}") from exc
    if training["kind"] == "plant":
        assert extended is not None
        candidate, training["model_id"] = _plant_artefact(extended, work / "candidate.plant")
    elif training["kind"] == PLANT_GRU:
        candidate, training["model_id"] = (
            Path(training["residual"]["path"]),
            training["residual"]["model_id"],
        )
    model_id = training["model_id"]
    result["model_id"] = model_id
    result["training"] = {k: v for k, v in training.items() if k != "data"}
    # 5 validation: current, candidate, oracle (same strokes)
    strokes = validation_strokes(
        opts.validation_runs_n, opts.seed + 11, limits.min_mm, limits.max_mm
    )
    traces: dict[str, list[RunTrace]] = {}
    twins = opts.twins
    sets_n = 2 + (0 if twins is None else 3 + int(opts.oracle_repeat) + int(opts.oracle_hair))
    with _stage(opts, "validation"), _bar(opts, sets_n * len(strokes), "validation") as bar:
        traces["before"] = asyncio.run(run_validation(target, strokes, bar.update))
        meta = {
            "label": "rcs calibrate",
            "steps_recorded": rec.steps_n,
            "steplog_sha256": training["data"][0]["sha256"] if training["data"] else "",
            "kind": training["kind"],
            "variant": training["variant"] if training["kind"] == "gru" else "",
            "test_mae_mm": training["metrics"][METRIC_OF_KIND[training["kind"]]]["mae_mm"],
            "trained_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        asyncio.run(_upload(target, candidate, model_id, meta))
        asyncio.run(_admin(target, ModelAction.ACTIVATE, model_id))
        try:
            traces["after"] = asyncio.run(run_validation(target, strokes, bar.update))
            if twins is not None:
                traces.update(
                    _validate_on_twins(
                        twins, strokes, before_stored, model_id, candidate, opts, bar.update
                    )
                )
        except BaseException:  # an unvalidated candidate never stays active
            with contextlib.suppress(Exception):
                asyncio.run(_admin(target, ModelAction.ROLLBACK))
            raise
    from tools.inprocess import write_traces

    for name, tr in traces.items():
        result[name] = metrics_block(tr)
        write_traces(work / f"validation-{name}.csv", tr)
    result["oracle"] = None  # the true plant of a real robot is unknown
    cur, cand = per_run(traces["before"]), per_run(traces["after"])
    tests = {
        "step_max": paired_better(cur["step_max_mm"], cand["step_max_mm"]),
        "end": paired_better(cur["end_mm"], cand["end_mm"]),
    }
    accepted = acceptable(tests)
    result["acceptance"] = tests
    if twins is not None:
        # the twins met the same noise step for step: their differences are the compensators'
        result["same_noise"] = {
            k: result.pop(f"same_noise_{k}") for k in ("before", "after", "oracle")
        }
        result["oracle"] = result["same_noise"]["oracle"]
        orc, twin_after = per_run(traces["same_noise_oracle"]), per_run(traces["same_noise_after"])
        result["versus_oracle"] = {
            "step_max": paired_better(orc["step_max_mm"], twin_after["step_max_mm"]),
            "end": paired_better(orc["end_mm"], twin_after["end_mm"]),
        }
    result["accepted"] = accepted
    result["floor"] = robot_floor(opts.oracle_plant or extended, strokes, opts.seed)
    if result["floor"] is not None:
        result["floor"]["source"] = "true plant" if opts.oracle_plant else "extended plant"
    # 6 deployment
    with _stage(opts, "deploy"):
        deploy = opts.deploy == "force" or (accepted and opts.deploy == "auto")
        if not deploy:
            ack = asyncio.run(_admin(target, ModelAction.ROLLBACK))
        else:
            ack = asyncio.run(_admin(target, ModelAction.QUERY))
    result["deployed"] = deploy
    result["active_model_id_after"] = ack.active_model_id
    result["previous_model_id"] = ack.previous_model_id
    # 7 report
    with _stage(opts, "report"):
        if opts.report_dir is not None:
            result["report"] = str(write_report(result, traces, training, opts.report_dir))
    result["total_s"] = round(sum(opts.stages_s.values()), 2)
    return result


# -- loopback -----------------------------------------------------------------------------------
#: the simulated driver answers late when this machine is loaded (a real one within ms), and
#: a move's completion is polled in simulated time (at time scale 50 the drive's 0.25 s
#: margin is 5 ms of this machine's time): both are widened for the loopback slaves so that a
#: loaded machine is not taken for a drive fault (a 2.5 s margin, 50 ms here, was once
#: overrun with two benchmarks on the 2 cores: 10 s is 0.2 s)
LOOPBACK_SETS = (
    "drive.timeout_s=1.0",
    "drive.translation.timeout_margin_s=10.0",
    "drive.rotation.timeout_margin_s=10.0",
    # a robot not yet calibrated drifts from the command during a run of the excitation (the
    # reference robot open loop: 5.6 mm over a 120 mm stroke, 3.5 % on a robot whose lead
    # differs by direction): a following error by design here (docs/compensation.md)
    "translation.following_error_mm=50",
    # the same for the rotation (`rcs calibrate --axis rotation`: a belt 3 % off drifts 22° over
    # a 720° excitation run; the slave's limit grows with the travel, 10° + 5 % of it, which
    # holds such a belt, but the bench's belts add play and compliance to the drift)
    "rotation.following_error_deg=200",
)


@contextlib.contextmanager
def loopback_slave(
    plant_file: Path,
    logs: Path,
    *,
    time_scale: float,
    seed: int,
    extra: list[str] | None = None,
    name: str = "slave",
) -> Iterator[Target]:
    """A slave daemon process on 127.0.0.1 whose simulated robot is `plant_file`."""
    from tools.loopback import LoopbackError, LoopbackRun, start_loopback_slave

    with tempfile.TemporaryDirectory(prefix="rcs-calibrate-") as tmp:
        admin = Path(tmp) / "slave.sock"  # the admin connection's way in (its credential)
        spec = LoopbackRun(
            plant_file=str(plant_file),
            time_scale=time_scale,
            seed=seed,
            slave_set=[f'link.admin_socket="{admin}"', *(extra or [])],
        )
        log_path = logs / f"{name}.jsonl"
        try:
            slave, port = start_loopback_slave(
                spec, log_path, Path(tmp) / "port", name=name, timeout_s=60.0
            )
        except LoopbackError as exc:
            raise CalibrationError(f"{name} did not start: {exc}; see {log_path}") from exc
        with stopping(slave):
            yield Target("127.0.0.1", port, unix_path=str(admin))


#: the twins' compensator "the inversion of the true plant"
ORACLE = "oracle"
#: how far off `Twins.hair_off`'s plant is: its travel 1e-5 longer
HAIR_RATIO = 1e-5


class Twins:
    """Measurement twins (loopback only): a fresh slave process per compensator, each on the
    same plant file with the same noise seed and the same start, so that the same validation
    strokes meet the same noise step for step (common random numbers; the positioning between
    runs takes a fixed number of moves, `run_validation`). Two compensators are then compared
    on their own difference, not on two draws of the noise: on independent noise a ratio of
    maxima at the noise floor moves by ±50 % between two validations of the oracle itself.

    A twin runs a model of the calibrated slave's store (its artefact copied into a fresh
    store of its own and active from the start), the configured compensator (model id ""), or
    `ORACLE`."""

    def __init__(
        self,
        plant_file: Path,
        work: Path,
        *,
        time_scale: float,
        seed: int,
        store: Path,
        slave_set: list[str],
        axis: str = "translation",
    ) -> None:
        self.axis = axis  # whose compensator the twins differ in (the other stays configured)
        self.plant_file = Path(plant_file).resolve()
        self.work = work
        self.time_scale = time_scale
        self.seed = seed
        self.store = store
        self.slave_set = slave_set

    def _seed_store(self, name: str, model_id: str, artefact: Path | None) -> Path:
        from slave_daemon.compensation.store import ModelStore

        main = ModelStore(self.store)
        root = self.work / "twins" / name
        if root.exists():
            shutil.rmtree(root)
        twin = ModelStore(root)
        twin.open()
        if model_id:
            path = artefact if artefact is not None else main.verified_path(model_id)
            meta = main.meta(model_id) if main.has(model_id) else {}
            twin.add(path.read_bytes(), model_id, meta)
            twin.record_activation(model_id, self.axis)
        return root

    def hair_off(self, ratio: float = HAIR_RATIO) -> Path:
        """The true plant with its travel `ratio` longer (a scale effect shifted by it: 0.04 µm
        on a 4 mm step, a hundredth of the noise), as a plant file for an oracle's compensation.
        """
        spec = load_plant(self.plant_file)
        effects = [e.model_dump() for e in spec.effects]
        scale = [e for e in effects if e["name"] == "scale"]
        if scale:
            scale[0]["ratio"] += ratio
        else:
            effects.insert(0, {"name": "scale", "ratio": ratio})
        out = self.work / "twins" / "oracle-hair.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        PlantSpec.model_validate({**spec.model_dump(), "effects": effects}).dump(out)
        return out

    @contextlib.contextmanager
    def slave(
        self,
        name: str,
        model_id: str,
        artefact: Path | None = None,
        *,
        compensation_plant: Path | None = None,
    ) -> Iterator[Target]:
        if model_id == ORACLE:
            section = "compensation" + ("" if self.axis == "translation" else f".{self.axis}")
            sets = [
                *LOOPBACK_SETS,
                f'{section}.kind="model"',
                f'{section}.plant_file="{(compensation_plant or self.plant_file).resolve()}"',
            ]
        else:
            root = self._seed_store(name, model_id, artefact)
            sets = [f'compensation.store_dir="{root.resolve()}"', *LOOPBACK_SETS, *self.slave_set]
        with loopback_slave(
            self.plant_file,
            self.work / "logs",
            time_scale=self.time_scale,
            seed=self.seed,
            extra=sets,
            name=f"twin-{name}",
        ) as target:
            yield target


def calibrate_loopback(
    plant_file: Path,
    opts: Options,
    *,
    slave_set: list[str] | None = None,
    store_dir: Path | None = None,
    axis: str = "translation",
) -> dict[str, Any]:
    """Start a slave on `plant_file` and calibrate its `axis` (the rotation: axis.py); the
    validation is repeated on twins of it (`Twins`), one with the oracle."""
    plant = load_plant(plant_file)
    store = store_dir or opts.work / "store"
    logs = opts.work / "logs"
    sets = [f'compensation.store_dir="{store.resolve()}"', *LOOPBACK_SETS, *(slave_set or [])]
    with loopback_slave(
        plant_file, logs, time_scale=opts.time_scale, seed=opts.seed, extra=sets
    ) as target:
        opts.twins = Twins(
            plant_file,
            opts.work,
            time_scale=opts.time_scale,
            seed=opts.seed + 1,
            store=store,
            slave_set=slave_set or [],
            axis=axis,
        )
        opts.oracle_plant = plant
        if axis == "rotation":
            from tools.calibrate.axis import calibrate_rotation

            result = calibrate_rotation(target, opts)
        else:
            result = calibrate(target, opts)
        result["slave_port"] = target.port
    result["plant_file"] = str(plant_file)
    return result
