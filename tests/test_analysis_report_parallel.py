"""The analysis on every core gives what it gives in one process, bit for bit: the report's
JSON, markdown and figures, and the bootstrap replicates (also where Newton refits fail and
are given up); the forked map keeps its items' order, hands a worker's error to the caller,
and runs serially where asked to, nested, or on one item."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from firmware_shims.world.plant import PlantSpec, make_effect
from firmware_shims.world.plant.generate import generate_steplog
from tools.analysis import parallel
from tools.analysis.core import analyze
from tools.analysis.data import StepData, Units
from tools.analysis.fit import Fit, _NewtonRefit, bootstrap, fit_new
from tools.analysis.hidden.generator import generate
from tools.analysis.model import DataRanges, Model
from tools.analysis.replicates import parallel_bootstrap
from tools.analysis.report import to_out, write_report

pytestmark = pytest.mark.timeout(300)
ROOT = Path(__file__).resolve().parents[1]


def _report(tmp: Path, workers: str, monkeypatch: pytest.MonkeyPatch) -> dict[str, bytes]:
    monkeypatch.setenv(parallel.WORKERS_ENV, workers)
    spec = PlantSpec(
        sigma_mm=0.05,
        effects=[
            make_effect("step_saturation", knee_mm=3.5, slope=0.2),
            make_effect("backlash", gap_mm=0.3),
        ],
    )
    data = StepData.from_columns(generate_steplog(spec, 40, 30, seed=5))
    res = analyze(data, n_boot=8, seed=3)
    out = to_out(res, "steplog.csv", None, {"bootstrap": 8})
    write_report(res, out, tmp)
    files = {p.name: p.read_bytes() for p in sorted(tmp.iterdir())}
    return {"out.json": out.model_dump_json(indent=2).encode(), **files}


def test_parallel_report_is_the_serial_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("matplotlib")
    serial = _report(tmp_path / "serial", "1", monkeypatch)
    par = _report(tmp_path / "parallel", "2", monkeypatch)
    assert sorted(par) == [
        "noise.png",
        "out.json",
        "report.md",
        "residuals.png",
        "trajectories.png",
    ]
    for name, content in serial.items():
        assert par[name] == content, name
    assert b"step_saturation" in serial["out.json"]


def _fitted(runs: int) -> tuple[Fit, StepData, Units]:
    cols = generate({"step_saturation": {"knee_mm": 4.0, "slope": 0.2}}, 0.03, runs, 40, 3)
    data = StepData.from_columns(cols)
    model = Model.of(("step_saturation",), DataRanges.of(data))
    base = fit_new(Model.of((), model.ranges), data, None, None)
    return fit_new(model, data, base, "step_saturation"), data, Units.of(data)


@pytest.mark.parametrize("runs", [10, 60])
def test_parallel_bootstrap_is_the_serial_one(runs: int, monkeypatch: pytest.MonkeyPatch) -> None:
    # 10 runs: the curvature of the scores is poor, Newton refits fail (11 of 12)
    fit, data, units = _fitted(runs)
    calls: list[str] = []
    serial = bootstrap(fit, data, units, 12, 4, calls.append)
    monkeypatch.setenv(parallel.WORKERS_ENV, "2")
    ticks: list[str] = []
    par = parallel_bootstrap(fit, data, units, 12, 4, ticks.append)
    assert np.array_equal(serial, par)
    assert ticks == calls == ["bootstrap"] * 12


def test_gives_up_newton_as_the_serial_loop_does(monkeypatch: pytest.MonkeyPatch) -> None:
    """Newton refits that mostly fail (those of 3 in 4 resamplings, by a checksum of the
    weights): after 3 failures more than successes the rest go to L-BFGS-B directly, in the
    parallel replay as in the serial loop, also those whose Newton refit would converge."""
    fit, data, units = _fitted(60)
    real = _NewtonRefit._refit

    def mostly_failing(self: _NewtonRefit, w: np.ndarray) -> np.ndarray | None:
        return None if zlib.crc32(w.tobytes()) % 4 else real(self, w)

    monkeypatch.setattr(_NewtonRefit, "_refit", mostly_failing)
    serial = bootstrap(fit, data, units, 16, 1)
    monkeypatch.setenv(parallel.WORKERS_ENV, "2")
    assert np.array_equal(serial, parallel_bootstrap(fit, data, units, 16, 1))


def _worker_takes_one(tmp: Path, i: int) -> None:
    """The parent's first item waits (bounded) until a worker has taken an item, so that each
    test of the workers sees one work whatever the scheduler does."""
    mark = tmp / "worker-took-one"
    if not parallel.in_parent():
        mark.touch()
    elif i == 0:
        deadline = time.monotonic() + 60.0
        while not mark.exists() and time.monotonic() < deadline:
            time.sleep(0.005)


def test_pmap_keeps_order_and_uses_other_processes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(parallel.WORKERS_ENV, "2")
    items = list(range(40))

    def square(i: int) -> tuple[int, int]:
        _worker_takes_one(tmp_path, i)
        return i * i, os.getpid()

    out = parallel.pmap(square, items)
    assert [v for v, _ in out] == [i * i for i in items]
    assert len({pid for _, pid in out}) == 2  # the parent and one forked worker
    nested = parallel.pmap(lambda i: parallel.pmap(lambda j: (j, os.getpid()), [i, i]), [1, 2])
    for pair in nested:
        assert [v for v, _ in pair] == [pair[0][0]] * 2
        assert pair[0][1] == pair[1][1]  # a map inside a map: serial, in one process


def test_pmap_serial_while_another_thread_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    """A fork while another thread holds a lock (a logger's, an executor's) would leave the
    child waiting on it for ever: with a second thread alive the map stays in this process."""
    monkeypatch.setenv(parallel.WORKERS_ENV, "2")
    release = threading.Event()
    other = threading.Thread(target=release.wait, daemon=True)
    other.start()
    try:
        assert parallel.workers() == 1
        assert parallel.pmap(lambda _i: os.getpid(), [0, 1, 2]) == [os.getpid()] * 3
    finally:
        release.set()
        other.join()
    assert parallel.workers() == 2


def test_pmap_serial_with_one_worker(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(parallel.WORKERS_ENV, "1")
    assert parallel.workers() == 1
    assert parallel.pmap(lambda _i: os.getpid(), [0, 1, 2]) == [os.getpid()] * 3


def test_worker_error_reaches_the_caller(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(parallel.WORKERS_ENV, "2")

    def fail_in_worker(i: int) -> int:
        _worker_takes_one(tmp_path, i)
        if not parallel.in_parent():
            raise ValueError(f"item {i} cannot be fitted")
        return i

    with pytest.raises(ValueError, match="cannot be fitted"):
        parallel.pmap(fail_in_worker, list(range(20)))
    assert parallel.pmap(lambda i: i + 1, [1, 2, 3]) == [2, 3, 4]  # the map works after it


def test_worker_that_dies_is_one_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(parallel.WORKERS_ENV, "2")

    def die_in_worker(i: int) -> int:
        _worker_takes_one(tmp_path, i)
        if not parallel.in_parent():
            os._exit(3)
        return i

    with pytest.raises(parallel.WorkerError, match="ended without its results"):
        parallel.pmap(die_in_worker, list(range(20)))


@pytest.mark.parametrize("raw", ["two", "0", "-1"])
def test_bad_worker_count_is_one_line(raw: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(parallel.WORKERS_ENV, raw)
    with pytest.raises(ValueError, match=parallel.WORKERS_ENV):
        parallel.workers()


def test_critical_path_schedules_each_map_on_free_cores() -> None:
    trace = {"serial_cpu_s": 1.0, "maps": [[3.0, 1.0, 1.0, 1.0], [0.5, 0.5], []]}
    assert parallel.critical_path(trace, 1) == pytest.approx(8.0)
    assert parallel.critical_path(trace, 2) == pytest.approx(1.0 + 3.0 + 0.5)


def test_trace_is_written_when_the_process_ends(tmp_path: Path) -> None:
    out = tmp_path / "trace.json"
    code = (
        "from tools.analysis.parallel import pmap; pmap(lambda i: sum(range(10**5 * i)), [1, 2, 3])"
    )
    env = {**os.environ, parallel.TRACE_ENV: str(out), parallel.WORKERS_ENV: "2"}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=ROOT, timeout=60)
    trace = json.loads(out.read_text())
    assert len(trace["maps"]) == 1 and len(trace["maps"][0]) == 3
    assert all(cpu >= 0 for cpu in trace["maps"][0])
    assert 0 <= trace["serial_cpu_s"] <= trace["process_cpu_s"]
    assert parallel.critical_path(trace, 2) <= parallel.critical_path(trace, 1)
