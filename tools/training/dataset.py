"""Training data from step logs: the paper's windows (features.py), its target (the slave's
displacement), and the 70/30 split *by run*, so no test step was ever seen in training.

No torch here: the data set, the split and the oracle's noise floor are numpy, so the slave's
tests and the evaluation can use them without importing torch.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import structlog

from firmware_shims.world.plant import PlantSpec
from protocol.steplog import read_steplog
from slave_daemon.compensation.features import FEATURES, step_rows, windows
from slave_daemon.compensation.plant_model import PlantPredictor

log = structlog.get_logger("training.dataset")


@dataclass
class Dataset:
    x: np.ndarray  # (n, WINDOW_N, n_features) float32
    y: np.ndarray  # (n,) slave displacement, mm
    run_key: np.ndarray  # (n,) run index over all files (0..n_runs-1)
    u_mm: np.ndarray  # (n,) the step's displacement (feature 0)
    v_mm_s: np.ndarray  # (n,) master velocity
    start_mm: np.ndarray  # (n,) slave position before the step
    sources: list[dict]  # one per file: path, sha256, rows

    @property
    def n(self) -> int:
        return int(self.y.size)

    @property
    def n_runs(self) -> int:
        return int(self.run_key.max()) + 1 if self.n else 0

    def subset(self, mask: np.ndarray) -> Dataset:
        return Dataset(
            self.x[mask],
            self.y[mask],
            self.run_key[mask],
            self.u_mm[mask],
            self.v_mm_s[mask],
            self.start_mm[mask],
            self.sources,
        )

    def domain(self) -> dict[str, list[float]]:
        """Per-feature range of the training steps (the compensator's domain guard)."""
        last = self.x[:, -1, :]
        return {
            name: [float(last[:, i].min()), float(last[:, i].max())]
            for i, name in enumerate(FEATURES)
        }


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_steplogs(
    paths: list[str | os.PathLike[str]],
    displacement_column: str = "cmd_mm",
    axis: str = "translation",
) -> Dataset:
    """Read one axis's rows of step logs (`axis`: translation by default, the rows a log
    without axis columns holds; "rotation": its degrees, in the `_mm` fields), keep each run's
    steps in order, and build windows within each run.

    The model must learn the response to what the drive was sent; in an uncompensated log the
    command and the sent step are the same, so `cmd_mm` (the paper's input) is used. A log
    recorded with compensation would teach the compensated system: it is refused unless the
    sent step is named as the displacement (`displacement_column="sent_mm"`)."""
    xs, ys, keys, us, vs, starts, sources = [], [], [], [], [], [], []
    next_key = 0
    for path in map(Path, paths):
        cols = read_steplog(path, axis=axis)
        n = len(cols["run"])
        sources.append({"path": path.name, "sha256": _sha256(path), "rows": n})
        if n == 0:
            continue
        if displacement_column == "cmd_mm":
            differs = np.abs(cols["sent_mm"] - cols["cmd_mm"]) > 1e-6
            if differs.any():
                raise ValueError(
                    f"{path}: {int(differs.sum())} steps were sent compensated (sent_mm != "
                    "cmd_mm); train on an uncompensated recording, or pass "
                    "--displacement-column sent_mm"
                )
        order = np.lexsort((cols["step"], cols["run"]))
        run = cols["run"][order]
        u = cols[displacement_column][order]
        v = cols["master_v_mm_s"][order]
        before = cols["slave_before_mm"][order]
        d = cols["slave_after_mm"][order] - before
        first = np.ones(n, dtype=bool)
        first[1:] = run[1:] != run[:-1]
        run_index = np.cumsum(first) - 1
        pos = np.arange(n) - np.flatnonzero(first)[run_index]
        xs.append(windows(step_rows(u, v, d, first), pos))
        ys.append(d)
        keys.append(run_index + next_key)
        us.append(u)
        vs.append(v)
        starts.append(before)
        next_key += int(run_index[-1]) + 1
    if not ys:
        raise ValueError(f"no {axis} steps in {[str(p) for p in paths]}")
    ds = Dataset(
        np.concatenate(xs),
        np.concatenate(ys),
        np.concatenate(keys),
        np.concatenate(us),
        np.concatenate(vs),
        np.concatenate(starts),
        sources,
    )
    log.info("dataset", steps_n=ds.n, runs_n=ds.n_runs, files_n=len(paths))
    return ds


def split_by_run(ds: Dataset, test_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks (train, test): whole runs go to one side, about `test_fraction` of the
    steps to test. Runs are shuffled with `seed`."""
    if ds.n_runs < 2:
        raise ValueError("a split by run needs at least two runs")
    rng = np.random.default_rng(seed)
    order = rng.permutation(ds.n_runs)
    sizes = np.bincount(ds.run_key, minlength=ds.n_runs)
    cum = np.cumsum(sizes[order])
    n_test_runs = max(1, min(ds.n_runs - 1, int(np.searchsorted(cum, test_fraction * ds.n)) + 1))
    test_runs = order[:n_test_runs]
    test = np.isin(ds.run_key, test_runs)
    return ~test, test


def oracle_predictions(ds: Dataset, plant: PlantSpec) -> np.ndarray:
    """What an oracle that knows the true plant predicts for each step (the same predictor
    as the `model` compensator): the floor under any learned model's error."""
    out = np.empty(ds.n)
    starts = np.flatnonzero(np.r_[True, ds.run_key[1:] != ds.run_key[:-1]])
    ends = np.r_[starts[1:], ds.n]
    for a, b in zip(starts, ends, strict=True):
        pred = PlantPredictor(plant)
        command = float(ds.start_mm[a])
        for i in range(a, b):
            u, v = float(ds.u_mm[i]), float(ds.v_mm_s[i])
            out[i] = pred.predict(command, np.array([u]), v)[0]
            pred.observe(command, u, v, float(ds.y[i]))
            command += u
    return out


def errors(pred: np.ndarray, y: np.ndarray) -> dict[str, float]:
    e = np.asarray(pred, dtype=float) - np.asarray(y, dtype=float)
    return {
        "mae_mm": float(np.mean(np.abs(e))),
        "mse_mm2": float(np.mean(e * e)),
        "max_mm": float(np.max(np.abs(e))),
    }
