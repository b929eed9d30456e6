"""A map over forked worker processes for the analysis's independent fits.

The tasks are closures over the analysis's state (the step log, the accepted model), which
cannot be pickled: each call forks its workers, which inherit the closure, and only the
results come back (pickled, so bit for bit what the serial path computes). The items are
taken in turn from a shared counter by the parent and the workers alike (fits differ in cost
a hundredfold: a static split would leave a core idle), and the results are gathered in the
items' order, so the outcome never depends on which process ran what.

`RCS_ANALYZE_WORKERS` sets the number of processes (1: the serial path in this process);
without it, one per core this process may run on. Where `fork` is not available the map is
serial, and so is it while other threads run in this process (a lock one of them holds at the
fork would stay held in the child for ever). A map called inside a worker (or while one runs)
is serial too.

`RCS_ANALYZE_TRACE=PATH` writes, when the process ends, the CPU time of every item of every
map and of the process itself (JSON): `critical_path` turns it into the wall time the run
would take on free cores, a figure a machine that others share does not show.
"""

from __future__ import annotations

import atexit
import contextlib
import gc
import heapq
import json
import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")

WORKERS_ENV = "RCS_ANALYZE_WORKERS"
TRACE_ENV = "RCS_ANALYZE_TRACE"
MAX_WORKERS = 8

_busy = False  # a map is running in this process (a parent's or a worker's): nest serially
_in_worker = False  # this process is a forked worker of a map
_trace: list[list[tuple[float, bool]]] = []  # per map: (CPU s, run by the parent) per item


def workers() -> int:
    """The number of processes a map uses: the environment's `RCS_ANALYZE_WORKERS`, else the
    cores this process may run on; 1 where `fork` is not available or other threads run."""
    if "fork" not in mp.get_all_start_methods() or threading.active_count() > 1:
        return 1
    raw = os.environ.get(WORKERS_ENV, "").strip()
    if raw:
        try:
            n = int(raw)
        except ValueError:
            raise ValueError(f"{WORKERS_ENV}={raw!r}: give a whole number of workers") from None
        if n < 1:
            raise ValueError(f"{WORKERS_ENV}={raw!r}: give at least 1 worker")
        return min(n, MAX_WORKERS)
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_WORKERS))


def in_parent() -> bool:
    """False inside a worker of a map (what only the parent should do, e.g. a progress bar)."""
    return not _in_worker


class WorkerError(RuntimeError):
    """A worker of a map ended without its results."""


def pmap(fn: Callable[[T], R], items: Sequence[T], n_workers: int | None = None) -> list[R]:
    """`[fn(x) for x in items]`, the items shared between forked processes."""
    if _busy or not os.environ.get(TRACE_ENV):
        return _pmap(fn, items, n_workers)

    def timed(x: T) -> tuple[R, float, bool]:
        t0 = time.process_time()
        out = fn(x)
        return out, time.process_time() - t0, in_parent()

    done = _pmap(timed, items, n_workers)
    if not _trace:
        atexit.register(_write_trace, Path(os.environ[TRACE_ENV]))
    _trace.append([(cpu, parent) for _, cpu, parent in done])
    return [out for out, _, _ in done]


def _write_trace(path: Path) -> None:
    parent_items = sum(cpu for m in _trace for cpu, parent in m if parent)
    trace = {
        "process_cpu_s": time.process_time(),
        "serial_cpu_s": time.process_time() - parent_items,  # the parent's, outside the maps
        "maps": [[cpu for cpu, _ in m] for m in _trace],
    }
    path.write_text(json.dumps(trace), encoding="utf-8")


def critical_path(trace: dict[str, Any], cores: int) -> float:
    """The wall time (s) of a traced run on `cores` free cores: its serial CPU, and each map's
    items taken in order by whichever process is free first."""
    total = float(trace["serial_cpu_s"])
    for items in trace["maps"]:
        free = [0.0] * max(1, cores)
        for cpu in items:
            heapq.heappush(free, heapq.heappop(free) + cpu)
        total += max(free)
    return total


def _pmap(fn: Callable[[T], R], items: Sequence[T], n_workers: int | None) -> list[R]:
    global _busy, _in_worker
    n = min(workers() if n_workers is None else n_workers, len(items))
    if n <= 1 or _busy:
        return [fn(x) for x in items]
    ctx = mp.get_context("fork")
    counter = ctx.Value("l", 0)  # the next item to take, shared by every process of the map

    def take() -> int:
        with counter.get_lock():
            i = int(counter.value)
            counter.value = i + 1
        return i

    def share() -> dict[int, R]:
        done: dict[int, R] = {}
        while (i := take()) < len(items):
            done[i] = fn(items[i])
        return done

    sys.stdout.flush()
    sys.stderr.flush()
    # the collector of a worker would touch every object it inherited, copying the pages
    # they sit on: frozen, they are left out of its collections
    gc.freeze()
    children: list[tuple[int, int]] = []  # (pid, read end of its pipe)
    _busy = True
    complete = False
    try:
        for _ in range(n - 1):
            r, w = os.pipe()
            pid = os.fork()
            if pid == 0:  # the worker: its share, sent back pickled, then gone
                _in_worker = True
                os.close(r)
                _worker(share, w)
            os.close(w)
            children.append((pid, r))
        gc.unfreeze()
        results: dict[int, Any] = share()
        for pid, r in children:
            results.update(_collect(pid, r))
        complete = True
    finally:
        gc.unfreeze()
        _busy = False
        for pid, r in children:
            _reap(pid, r, kill=not complete)
    return [results[i] for i in range(len(items))]


def _worker(share: Callable[[], dict[int, Any]], w: int) -> None:
    code = 0
    try:
        try:
            payload = pickle.dumps(("ok", share()), protocol=pickle.HIGHEST_PROTOCOL)
        except BaseException as exc:  # handed to the parent, which raises it
            payload = pickle.dumps(("error", exc))
        with os.fdopen(w, "wb") as f:
            f.write(payload)
    except BaseException:  # the parent reports a worker without results
        code = 1
    finally:
        os._exit(code)


def _collect(pid: int, r: int) -> dict[int, Any]:
    with os.fdopen(os.dup(r), "rb") as f:
        data = f.read()
    if not data:
        raise WorkerError(f"analysis worker {pid} ended without its results")
    msg = pickle.loads(data)
    if msg[0] == "error":
        raise msg[1]
    return dict(msg[1])


def _reap(pid: int, r: int, kill: bool) -> None:
    """Close a worker's pipe and wait for it (ended first when the map failed: its share
    is of no use)."""
    os.close(r)
    if kill:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    with contextlib.suppress(ChildProcessError):
        os.waitpid(pid, 0)
