"""Loopback mode: the real slave and master daemons as two OS processes on 127.0.0.1 (an
ephemeral port), with simulated hardware behind every boundary. This is the README's main job,
the end-to-end test and the data recorder of the offline tooling."""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_shims.daemon.config import load_config
from protocol.steplog import (
    EVENT_STATUSES,
    LINK_DOWN,
    REQUIRED_COLUMNS,
    read_steplog,
    write_steplog,
)
from tools.procs import DaemonProcess, ProcessError, start_master, start_slave, stopping


class LoopbackError(RuntimeError):
    """A run is missing, faulted or did not finish: the message names the run and why."""


class LoopbackInterrupted(LoopbackError):
    """Ctrl-C: the steps that ran are in `step_log` (`steps` rows)."""

    def __init__(self, step_log: Path, steps: int, logs_dir: Path) -> None:
        self.step_log, self.steps, self.logs_dir = step_log, steps, logs_dir
        super().__init__(f"interrupted after {steps} steps")


@dataclass
class LoopbackRun:
    """What to run. `slave_set`/`master_set` are extra `--set key=value` overrides."""

    profile: str = "uniform"
    distance_mm: float = 120.0
    step_mm: float = 5.0
    steps_mm: tuple[float, float] = (3.0, 5.0)
    velocity_mm_s: float = 10.0
    runs: int = 1
    seed: int = 0
    time_scale: float = 10.0
    sigma_mm: float | None = None
    plant_file: str | None = None
    slave_set: list[str] = field(default_factory=list)
    master_set: list[str] = field(default_factory=list)
    timeout_s: float = 120.0


@dataclass
class LoopbackResult:
    step_log: Path
    logs_dir: Path
    columns: dict[str, np.ndarray]
    exit_codes: list[int]
    summary: dict[str, Any]


#: where the simulated carriage starts for the operator profile: on the lower soft limit, so
#: that the longest operator target (the paper's 120 mm, the whole active stroke) ends on the
#: upper one (a carriage that comes back from a retract within the limits' 0.5 mm band of
#: its start runs the next stroke)
OPERATOR_START_MM = 15.0
#: the profiles played by the operator model (operator-steer: the hand steering as it goes)
OPERATOR_PROFILES = ("operator", "operator-steer")


def slave_overrides(spec: LoopbackRun) -> list[str]:
    sets = [
        "link.host=127.0.0.1",
        "link.port=0",
        "link.plaintext=true",
        f"time_scale={spec.time_scale}",
        f"drive.seed={spec.seed}",
        'force.backend="sim"',
    ]
    if not any(s.startswith("drive.backend") for s in spec.slave_set):
        # the simulated AZD-KD shares a loaded machine: its answers get 0.5 s, not 100 ms
        sets.append("drive.timeout_s=0.5")
    if spec.profile in OPERATOR_PROFILES and not any(
        s.startswith("drive.start_mm") for s in spec.slave_set
    ):
        # the operator's strokes span the whole active stroke: it starts on the lower limit
        sets.append(f"drive.start_mm={OPERATOR_START_MM}")
    if spec.sigma_mm is not None:
        sets.append(f"drive.sigma_mm={spec.sigma_mm}")
    if spec.plant_file is not None:
        sets.append(f'drive.plant_file="{Path(spec.plant_file).resolve()}"')
    return sets + spec.slave_set


def _link_timeout(spec: LoopbackRun) -> list[str]:
    """The link timeout set on either side, for the master too: both ends must share it (the
    master refuses a slave that advertises another), and the loopback pair is one robot."""
    return [s for s in spec.slave_set if s.replace(" ", "").startswith("link.link_timeout_s=")]


def master_overrides(spec: LoopbackRun, port: int, run: int, log_path: Path) -> list[str]:
    direction = 1.0 if run % 2 == 0 else -1.0  # odd runs retract back along the stroke
    mode = "uniform" if spec.profile in ("uniform", "rotate-advance") else "varying"
    sets = [
        "link.host=127.0.0.1",
        f"link.port={port}",
        "link.plaintext=true",
        f"time_scale={spec.time_scale}",
        "exit_when_done=true",
        f"run_id={run}",
        f'step_log="{log_path}"',
        "reconnect.give_up_after_s=10.0",
        f"translation.mode={mode}",
        f"translation.step_mm={spec.step_mm}",
        f"motion.seed={spec.seed * 1000 + run}",
    ]
    sets += _link_timeout(spec)
    if spec.profile in OPERATOR_PROFILES:  # the operator model: its own targets, there and back
        steer = ["motion.steer_prob=0.5"] if spec.profile == "operator-steer" else []
        return [*sets, 'motion.backend="operator"', *steer, *spec.master_set]
    profile = {"uniform": "uniform", "rotate-advance": "rotate_advance"}.get(spec.profile)
    sets += [
        f'motion.profile="{profile or "varying"}"',
        f"motion.distance_mm={direction * spec.distance_mm}",
        f"motion.velocity_mm_s={spec.velocity_mm_s}",
        f"motion.steps_mm=[{spec.steps_mm[0]}, {spec.steps_mm[1]}]",
    ]
    return sets + spec.master_set


def run_failure(run: int, code: int, part: Path, master_log: Path) -> str | None:
    """Why run `run` failed, in one line, or None: the master exited non-zero (its own
    `rcs-master: ...` line says why), its step log is missing or has no step, or a step in it
    is not DONE."""
    if code != 0:
        lines = master_log.read_text(errors="replace").splitlines()
        starts = [i for i, line in enumerate(lines) if line.startswith("rcs-master:")]
        why = "no reason given"
        if starts:  # the master's line and its indented continuation (one per bad field)
            i = starts[-1]
            said = [lines[i].removeprefix("rcs-master:").strip()]
            said += [ln.strip() for ln in lines[i + 1 :] if ln.startswith("  ")]
            why = " ".join(said)
        return f"run {run}: master exited with {code}: {why} (see {master_log})"
    if not part.exists():
        return f"run {run}: missing, the master wrote no step log (see {master_log})"
    cols = read_steplog(part, axis=None)  # a rotation step not DONE fails the run too
    if cols["run"].size == 0:
        return f"run {run}: missing, no step in its step log (see {master_log})"
    if "status" in cols:
        bad = np.flatnonzero(cols["status"] != "DONE")
        if bad.size:
            i = int(bad[0])
            return (
                f"run {run}: faulted, step {int(cols['step'][i])} {cols['status'][i]}/"
                f"{cols['reason'][i]} ({bad.size} step(s) not DONE; see {master_log})"
            )
    return None


def check_configs(spec: LoopbackRun) -> None:
    """Both daemons' configurations as the runs will give them (there and back), validated
    here before anything starts or any file is made: raises `ConfigError`."""
    from master_daemon.config import MasterConfig
    from slave_daemon.config import SlaveConfig

    load_config(SlaveConfig, None, slave_overrides(spec))
    for run in range(min(spec.runs, 2)):
        load_config(MasterConfig, None, master_overrides(spec, 1, run, Path("steps.csv")))


def run_loopback(
    spec: LoopbackRun,
    out: Path,
    logs_dir: Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> LoopbackResult:
    """Start the slave, run `spec.runs` master processes one after the other against it, stop the
    slave, merge the step logs into `out`, and summarise; `progress(done, runs)` after each run.
    A run that is missing or faulted stops the series: the step logs so far are still merged
    into `out`, then `LoopbackError` names the run and the reason. On Ctrl-C the steps that ran
    are merged into `out` all the same (`LoopbackInterrupted`)."""
    check_configs(spec)
    out = Path(out)
    logs_dir = Path(logs_dir) if logs_dir else out.with_suffix(".logs")
    logs_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="rcs-loopback-") as tmp:
        codes: list[int] = []
        parts: list[Path] = []
        failure: str | None = None
        interrupted: list[Path] | None = None
        try:
            slave, port = start_loopback_slave(
                spec, logs_dir / "slave.jsonl", Path(tmp) / "slave.port"
            )
            with stopping(slave):
                for run in range(spec.runs):
                    part = Path(tmp) / f"run{run}.csv"
                    mlog_path = logs_dir / f"master-run{run}.jsonl"
                    master = start_master(
                        f"master run {run}", master_overrides(spec, port, run, part), mlog_path
                    )
                    with stopping(master, timeout_s=5.0):
                        try:
                            code = master.wait(spec.timeout_s)
                        except ProcessError:
                            code = -1
                            failure = (
                                f"run {run}: did not finish within {spec.timeout_s} s "
                                f"(see {mlog_path})"
                            )
                    codes.append(code)
                    if part.exists():
                        parts.append(part)
                    failure = failure or run_failure(run, code, part, mlog_path)
                    if failure is not None:
                        break
                    if progress is not None:
                        progress(run + 1, spec.runs)
        except KeyboardInterrupt:
            interrupted = [*parts, Path(tmp) / f"run{len(parts)}.csv"]  # + the one running
        if interrupted is not None:
            done = [
                p for p in dict.fromkeys(interrupted) if _readable(p)
            ]  # killed mid-row: dropped
            steps = int(_merge(done, out)[0]["run"].size) if done else 0
            raise LoopbackInterrupted(out, steps, logs_dir)
        columns, events = _merge(parts, out)
    if failure is not None:
        raise LoopbackError(f"{failure}; {len(parts)} of {spec.runs} run(s) in {out}")
    summary = summarise(columns, spec)
    summary["link_outages"] = int(np.sum(events.get("status", np.array([])) == LINK_DOWN))
    return LoopbackResult(out, logs_dir, columns, codes, summary)


def start_loopback_slave(
    spec: LoopbackRun, log_path: Path, ready: Path, *, name: str = "slave", timeout_s: float = 30.0
) -> tuple[DaemonProcess, int]:
    """The slave of `spec`, listening: (process, port); `LoopbackError` if it exits first or
    is not listening within `timeout_s`."""
    try:
        return start_slave(name, slave_overrides(spec), log_path, ready, timeout_s=timeout_s)
    except ProcessError as exc:
        why = f"not listening after {timeout_s:g} s"
        if exc.returncode is not None:
            why = f"exited with {exc.returncode} before listening"
        raise LoopbackError(f"slave {why}") from exc


def _readable(path: Path) -> bool:
    try:
        return path.exists() and read_steplog(path)["run"].size > 0
    except (OSError, ValueError, KeyError):
        return False


def _merge(parts: list[Path], out: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Concatenate the runs' step logs into `out`, event rows and rotation rows included;
    returns the translation step rows (the rotation's combined steps counted in them) and the
    event rows."""
    merged: dict[str, list] = {}
    for part in parts:
        cols = read_steplog(part, events=True, axis=None)  # every axis: the merge loses no row
        for key, values in cols.items():
            merged.setdefault(key, []).extend(values.tolist())
    columns = {k: np.asarray(v) for k, v in merged.items()}
    if not columns:  # no run wrote a row: an empty step log (its header) all the same
        columns = {c: np.array([]) for c in REQUIRED_COLUMNS}
    write_steplog(out, columns)
    if "axis" in columns:  # the summary is the translation's
        columns = {k: v[columns["axis"] != "rotation"] for k, v in columns.items()}
    if "status" not in columns:
        return columns, {}
    is_event = np.isin(columns["status"], EVENT_STATUSES)
    rotation = columns["axis"] == "rotation" if "axis" in columns else np.zeros_like(is_event)
    return (
        {k: v[~is_event & ~rotation] for k, v in columns.items()},
        {k: v[is_event] for k, v in columns.items()},
    )


def summarise(cols: dict[str, np.ndarray], spec: LoopbackRun | None = None) -> dict[str, Any]:
    """Steps, per-step errors (slave displacement minus command) and end-of-run errors."""
    if cols["run"].size == 0:
        return {"steps": 0, "runs": 0}
    d = cols["slave_after_mm"] - cols["slave_before_mm"]
    step_err = d - cols["cmd_mm"]
    runs = sorted(set(cols["run"].tolist()))
    finals, travels, cmd_sums = [], [], []
    for r in runs:
        m = cols["run"] == r
        finals.append(float(cols["master_mm"][m][-1] - cols["slave_after_mm"][m][-1]))
        # the run starts where its first step's target minus that step lies (slave frame)
        start = (
            cols["target_mm"][m][0]
            if "target_mm" in cols
            else cols["slave_before_mm"][m][0] + cols["cmd_mm"][m][0]
        ) - cols["cmd_mm"][m][0]
        travels.append(float(cols["master_mm"][m][-1] - start))
        cmd_sums.append(float(cols["cmd_mm"][m].sum()))
    summary: dict[str, Any] = {
        "steps": int(cols["run"].size),
        "runs": len(runs),
        "mean_abs_step_error_mm": float(np.mean(np.abs(step_err))),
        "mean_step_error_mm": float(np.mean(step_err)),
        "std_step_error_mm": float(np.std(step_err, ddof=1)) if step_err.size > 1 else 0.0,
        "max_abs_step_error_mm": float(np.max(np.abs(step_err))),
        "final_error_mm": finals,
        "max_abs_final_error_mm": float(np.max(np.abs(finals))),
        "commanded_sum_mm": cmd_sums,
        "master_travel_mm": travels,
    }
    if "rtt_ms" in cols and "move_ms" in cols:
        overhead = cols["rtt_ms"] - cols["move_ms"]
        summary["step_overhead_ms_p50"] = float(np.nanpercentile(overhead, 50))
        summary["step_overhead_ms_p99"] = float(np.nanpercentile(overhead, 99))
    lag = cols.get("lag_ms")
    if lag is not None and np.isfinite(lag).any():  # tracking lag, master's clock
        summary["tracking_lag_ms_p50"] = float(np.nanpercentile(lag, 50))
        summary["tracking_lag_ms_p99"] = float(np.nanpercentile(lag, 99))
        summary["tracking_lag_ms_max"] = float(np.nanmax(lag))
    if "trail_mm" in cols and np.isfinite(cols["trail_mm"]).any():
        summary["trail_mm_max"] = float(np.nanmax(np.abs(cols["trail_mm"])))
    if "combined" in cols and np.isfinite(cols["combined"]).any():  # both axes at once
        summary["combined_steps"] = int(np.nansum(cols["combined"]))
    if spec is not None:
        summary["profile"] = spec.profile
        summary["distance_mm"] = spec.distance_mm
    return summary
