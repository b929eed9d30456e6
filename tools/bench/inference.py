"""onnxruntime single-step inference as the slave runs it (one window, batch 1, one thread),
the whole compensation per step (window + inversion; the combined compensator — a plant plus a
learned residual — on one repeated step and over a recorded sequence of varied steps), and the
slave's resident memory with the model loaded (measured in a fresh process that imports the
slave daemon and builds it). Beside each row's percentiles: the share of calls the scheduler
left alone and their p99 (on a machine shared with other jobs, the code's own tail)."""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tools.bench import BenchResult, percentiles

NAME = "inference"
DESCRIPTION = (
    "onnxruntime single-step inference and per-step compensate() p50/p99 (the combined "
    "compensator included), slave RSS with the model loaded"
)
TARGET_P99_US = 100.0
#: steps in the recorded sequence the last row replays
SEQUENCE_N = 300

_RSS_CODE = """
import json, sys
def rss_mib():
    for line in open('/proc/self/status'):
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024
out = {'python_mib': rss_mib()}
from slave_daemon.app import SlaveApp
from slave_daemon.config import SlaveConfig
out['slave_imported_mib'] = rss_mib()
cfg = {'link': {'port': 0, 'plaintext': True}, 'compensation': {'kind': sys.argv[1]}}
if sys.argv[2]:
    cfg['compensation']['model_file'] = sys.argv[2]
app = SlaveApp(SlaveConfig.model_validate(cfg))
out['slave_with_model_mib'] = rss_mib()
out['torch_loaded'] = 'torch' in sys.modules
print(json.dumps(out))
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", help="ONNX artefact (default: the shipped default model)")
    parser.add_argument("--n", type=int, default=5000, help="inferences to time")
    parser.add_argument(
        "--combined",
        help="a plant + learned residual artefact (rcs calibrate's plant+gru candidate); "
        "default: the reference plant with the shipped model as its residual",
    )


#: a call the scheduler took the CPU from for longer than this (wall − thread CPU time, µs)
#: is "disturbed": on a shared machine the undisturbed calls' p99 is the code's own
DISTURBED_US = 20.0

#: per call: wall time (µs) and the part of it this thread was not running (µs)
Samples = tuple[list[float], list[float]]


def _timed(fn) -> tuple[float, float]:
    """One call: its wall time and the wall time it did not run (µs); the CPU clock is read
    outside the wall interval, so its own cost is not timed."""
    c0 = time.thread_time_ns()
    t0 = time.perf_counter_ns()
    fn()
    t1 = time.perf_counter_ns()
    c1 = time.thread_time_ns()
    wall = t1 - t0
    return wall / 1e3, max(wall - (c1 - c0), 0) / 1e3


def _time(fn, n: int) -> Samples:
    for _ in range(min(200, n)):
        fn()
    wall, stolen = [], []
    for _ in range(n):
        w, s = _timed(fn)
        wall.append(w)
        stolen.append(s)
    return wall, stolen


def _row(what: str, samples: Samples) -> dict[str, Any]:
    """A table row: the calls' percentiles, and the share of calls the scheduler left alone
    with their p99."""
    wall, stolen = np.asarray(samples[0]), np.asarray(samples[1])
    alone = wall[stolen <= DISTURBED_US]
    return {
        "what": what,
        **percentiles(wall),
        "undisturbed_%": 100.0 * alone.size / max(wall.size, 1),
        "undisturbed_p99": float(np.percentile(alone, 99)) if alone.size else math.nan,
    }


def run(args: argparse.Namespace) -> BenchResult:
    from firmware_shims.daemon.logs import configure_logging
    from firmware_shims.world.plant import default_plant
    from protocol.messages import Axis
    from slave_daemon.compensation import CompensationConfig, StepContext, build_compensator
    from slave_daemon.compensation.compensators import PhysicsPredictor, PredictiveCompensator
    from slave_daemon.compensation.features import FeatureWindow
    from slave_daemon.compensation.onnx import DEFAULT_MODEL, OnnxModel
    from slave_daemon.compensation.watch import WatchedCompensator

    for option, given in (("--model", args.model), ("--combined", args.combined)):
        if given and not Path(given).is_file():  # before any timing starts
            raise SystemExit(f"rcs bench inference: {option} {given}: no such file")
    configure_logging("console", "warning")  # as quiet as the slave's: no debug line is timed
    load_before = os.getloadavg()
    path = args.model or str(DEFAULT_MODEL)
    model = OnnxModel(path)
    win = FeatureWindow()
    for _ in range(3):
        win.push(4.0, 10.0, 3.9)
    x = win.window(4.0, 10.0)
    model.window_one[...] = x
    rows = [
        _row("onnxruntime run, 1 window", _time(lambda: model.predict(x), args.n)),
        _row(
            "onnxruntime one-window session (bound buffers: the per-step path)",
            _time(model.predict_one, args.n),
        ),
    ]
    ctx = StepContext(Axis.TRANSLATION, 4.0, 60.0, 10.0, 56.0, 56.0)
    for kind in ("paper", "inverse"):
        comp = build_compensator(CompensationConfig(kind=kind, model_file=path, feedback=True))
        rows.append(
            _row(f"compensate() {kind}+feedback", _time(lambda c=comp: c.compensate(ctx), args.n))
        )
    combined, combined_what = _combined(args.combined, path)
    watched = WatchedCompensator(combined)
    plant = getattr(combined.predictor, "plant", None)  # None: a learned model alone
    spec = plant.spec if plant is not None else default_plant()
    plant_only = PredictiveCompensator(
        PhysicsPredictor(spec),
        rule="inverse",
        feedback=True,
        max_correction_mm=1.0,
    )
    runs_repeated = _runs_per_call(combined, ctx)
    sequence, runs_varied = _sequence(combined, spec, args.n)
    rows += [
        _row(
            f"plant + learned residual, 1 prediction ({combined_what})",
            _time(lambda: combined.predictor.predict_one(ctx, 4.0), args.n),
        ),
        _row(
            "compensate() plant + learned residual, inverse+feedback (one step repeated, as "
            "in a steady stroke)",
            _time(lambda: combined.compensate(ctx), args.n),
        ),
        _row(
            "compensate() its plant alone (kind model), inverse+feedback",
            _time(lambda: plant_only.compensate(ctx), args.n),
        ),
        _row(
            "the combined step through the slave's compensation watch (its prediction of "
            "the sent step)",
            _time(lambda: watched.compensate(ctx), args.n),
        ),
        _row(
            f"compensate() plant + learned residual, {SEQUENCE_N} varied steps "
            "(bracketing included)",
            sequence,
        ),
    ]
    for r in rows:
        r.update({k: round(v, 2) for k, v in r.items() if isinstance(v, float)})
    rss = {}
    for kind, model_file in (("none", ""), ("inverse", path)):
        proc = subprocess.run(
            [sys.executable, "-c", _RSS_CODE, kind, model_file],
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        )
        rss[kind] = json.loads(proc.stdout.strip().splitlines()[-1])
    p99 = float(rows[0]["p99"])
    combined_p99 = float(rows[5]["p99"])
    load = [round(a, 2) for a in (*load_before, *os.getloadavg())]
    figures = {
        "model_id": model.model_id,
        "inference_p50_us": rows[0]["p50"],
        "inference_p99_us": p99,
        "inference_one_window_p99_us": rows[1]["p99"],
        "compensate_inverse_p99_us": rows[3]["p99"],
        "combined_prediction_p99_us": rows[4]["p99"],
        "compensate_combined_p50_us": rows[5]["p50"],
        "compensate_combined_p99_us": combined_p99,
        "compensate_plant_p99_us": rows[6]["p99"],
        "compensate_combined_watched_p99_us": rows[7]["p99"],
        "compensate_combined_sequence_p99_us": rows[8]["p99"],
        "compensate_combined_undisturbed_p99_us": rows[5]["undisturbed_p99"],
        "compensate_combined_sequence_undisturbed_p99_us": rows[8]["undisturbed_p99"],
        "combined_model_runs_per_step": round(runs_repeated, 2),
        "combined_model_runs_per_varied_step": round(runs_varied, 2),
        "target_p99_us": TARGET_P99_US,
        "meets_target": bool(p99 <= TARGET_P99_US),
        "load_average_before_after": load,
        "rss_python_mib": round(rss["none"]["python_mib"], 1),
        "rss_slave_no_model_mib": round(rss["none"]["slave_with_model_mib"], 1),
        "rss_slave_with_model_mib": round(rss["inverse"]["slave_with_model_mib"], 1),
        "torch_in_slave": rss["inverse"]["torch_loaded"],
    }
    notes = [
        f"model {model.model_id}; times in µs; target p99 ≤ {TARGET_P99_US:.0f} µs "
        f"({'met' if figures['meets_target'] else 'NOT met'})",
        f"load average (1, 5, 15 min) before {load[:3]}, after {load[3:]} on "
        f"{os.cpu_count()} CPUs: p99 on a shared machine is an upper bound; undisturbed: the "
        f"calls the scheduler took the CPU from for at most {DISTURBED_US:.0f} µs (wall − "
        "thread CPU time), the code's own p99",
        f"the combined compensator's learned-model runs per compensate(): the repeated step "
        f"{figures['combined_model_runs_per_step']}, the varied steps "
        f"{figures['combined_model_runs_per_varied_step']} a move",
        f"slave RSS: bare python {figures['rss_python_mib']} MiB, slave without a model "
        f"{figures['rss_slave_no_model_mib']} MiB, with the model loaded "
        f"{figures['rss_slave_with_model_mib']} MiB (torch loaded: {figures['torch_in_slave']})",
    ]
    return (
        BenchResult(NAME, rows, figures, notes)
        .with_target("inference p99", p99, TARGET_P99_US, unit=" µs")
        .with_target(
            "plant + learned residual, one prediction p99",
            float(rows[4]["p99"]),
            TARGET_P99_US,
            unit=" µs",
        )
        .with_target(
            "plant + learned residual, compensate() p99", combined_p99, TARGET_P99_US, unit=" µs"
        )
    )


class _Runs:
    """Counts the runs of a compensator's learned model (one or two windows each) while on."""

    def __init__(self, comp: Any) -> None:
        self.n = 0
        model = getattr(comp.predictor, "model", None)
        for name in ("predict_one", "predict_two"):
            if model is not None:
                run = getattr(model, name)
                setattr(model, name, self._counted(run))
        self._model = model

    def _counted(self, run: Any) -> Any:
        def counted() -> Any:
            self.n += 1
            return run()

        return counted

    def off(self) -> None:
        if self._model is not None:
            for name in ("predict_one", "predict_two"):
                delattr(self._model, name)  # the class's own methods again


def _runs_per_call(comp: Any, ctx: Any, n: int = 10) -> float:
    """The learned model's runs per compensate() of `ctx` repeated (after a first call)."""
    comp.compensate(ctx)
    runs = _Runs(comp)
    for _ in range(n):
        comp.compensate(ctx)
    runs.off()
    return runs.n / n


def _sequence(comp: Any, spec: Any, n: int) -> tuple[Samples, float]:
    """Per-step compensate() times over a recorded sequence of varied steps (0.02–10 mm,
    1–30 mm/s, both ways, pauses): the contexts of one closed loop on the plant `spec`,
    replayed (each step observed as recorded) until `n` steps are timed; and the learned
    model's runs per moving step while it was recorded."""
    from protocol.messages import Axis
    from slave_daemon.compensation import StepContext

    rng = np.random.default_rng(5)
    sim = spec.simulator(5)
    sim.reset(60.0)
    master = drive = 60.0
    steps = []
    runs = _Runs(comp)
    for i in range(SEQUENCE_N):
        sign = 1.0 if (i // 25) % 2 == 0 else -1.0
        size = float(rng.choice([rng.uniform(0.02, 0.5), rng.uniform(1, 5), rng.uniform(1, 10)]))
        cmd = 0.0 if rng.random() < 0.05 else sign * size
        v = sign * float(rng.uniform(1, 30))
        ctx = StepContext(Axis.TRANSLATION, cmd, master + cmd, v, sim.position_mm, drive, 2.0)
        sent = comp.compensate(ctx)
        d = sim.step(sent, math.copysign(abs(v), sent) if sent else 0.0)
        comp.observe(ctx, sent, d)
        steps.append((ctx, sent, d))
        master += cmd
        drive += sent
    runs.off()
    moves_n = sum(1 for ctx, _, _ in steps if ctx.cmd_delta_mu)
    wall: list[float] = []
    stolen: list[float] = []
    while len(wall) < n:
        comp.reset()
        for ctx, sent, d in steps:
            w, s = _timed(lambda c=ctx: comp.compensate(c))
            wall.append(w)
            stolen.append(s)
            comp.observe(ctx, sent, d)
    return (wall[:n], stolen[:n]), runs.n / max(moves_n, 1)


def _combined(artefact: str | None, shipped: str) -> tuple[Any, str]:
    """The combined compensator as the slave builds it: from a plant+gru artefact, or the
    reference plant with the shipped model as its residual (the same graph size class)."""
    from slave_daemon.compensation import CompensationConfig, build_compensator
    from slave_daemon.compensation.compensators import (
        OnnxPredictor,
        PhysicsPredictor,
        PredictiveCompensator,
    )

    if artefact:
        config = CompensationConfig(kind="inverse", model_file=artefact, feedback=True)
        comp = build_compensator(config)
        return comp, Path(artefact).name
    from firmware_shims.world.plant import default_plant

    predictor = PhysicsPredictor(default_plant(), residual=OnnxPredictor(shipped))
    comp = PredictiveCompensator(predictor, rule="inverse", feedback=True, max_correction_mm=1.0)
    return comp, "reference plant + the shipped model as residual"
