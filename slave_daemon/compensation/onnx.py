"""The learned-model artefact: one ONNX file that carries everything needed to use it.

The graph takes the raw feature windows (`features.py`) and returns the predicted slave
displacement in mm: the feature and target scaling are nodes of the graph, never re-typed here.
`metadata_props` carries:

    rcs_format     ARTEFACT_FORMAT
    model_id       "<arch>-<12 hex>": the first 12 hex digits of the sha256 of the file as it
                   was with the id's digits written as zeros (same length, same bytes
                   otherwise), so any change to the weights, graph or metadata changes the id,
                   and a damaged file no longer matches its own id
    input_spec     JSON: name, shape, dtype, features, feature_version, window_n, rest_row,
                   ratio_clip, and the training domain (per-feature min/max)
    output_spec    JSON: name, shape, units
    training       JSON: configuration, data, metrics (written by `rcs train`)

Loading refuses, with the path and the reason, anything that does not match what the slave
computes: a missing or unreadable file, another format, a wrong id, other features or window.
onnxruntime runs with one intra-op thread (the Pi has four cores and the drive loop needs one)
and full graph optimisation. One window at a time (the slave's per-step predictions) runs on a
second session of the same graph with the batch fixed at 1, whose input and output are numpy
buffers bound once (`window_one`, `predict_one`): about a third of the cost of a `run` call,
the same numbers (tests/test_compensation_replay.py); two candidates at once (the inversion's
first run) on a third, the batch fixed at 2 (`window_two`, `predict_two`). The slave needs
onnxruntime only (not the `onnx` package, which would cost another ~17 MiB): metadata and the
content check work on the file's bytes.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from slave_daemon.compensation.features import (
    FEATURE_VERSION,
    FEATURES,
    RATIO_CLIP,
    REST_ROW,
    WINDOW_N,
)

ARTEFACT_FORMAT = "rcs-compensator/1"
#: the training metadata key of a learned residual's plant (its canonical JSON object): the
#: artefact then runs as that plant's inversion plus the learned model of what it gets wrong
RESIDUAL_OF_PLANT = "residual_of_plant"
INPUT_NAME = "x"
OUTPUT_NAME = "y"
DEFAULT_MODEL = Path(__file__).with_name("models") / "default.onnx"


#: the inputs whose training range `in_domain` checks, and the margin beyond it (of the range)
DOMAIN_INPUTS = ("displacement_mm", "master_v_mm_s")
DOMAIN_MARGIN = 0.05

MODEL_ID_RE = re.compile(r"^(gru|lstm)-[0-9a-f]{12}$")


def placeholder_id(arch: str) -> str:
    """The id written while the content hash is taken (same length as the real one)."""
    return f"{arch}-{'0' * 12}"


def content_digest(data: bytes, model_id: str) -> str:
    """sha256 of an artefact's bytes with its id's digits zeroed (what the id was made of)."""
    own, blank = model_id.encode(), placeholder_id(model_id.split("-")[0]).encode()
    if data.count(own) != 1:
        raise ValueError(f"model id {model_id!r} occurs {data.count(own)} times in the file")
    return hashlib.sha256(data.replace(own, blank)).hexdigest()


def input_spec(domain: dict[str, list[float]] | None = None) -> dict[str, Any]:
    """What the slave feeds the graph: written by the exporter, checked by the loader."""
    return {
        "name": INPUT_NAME,
        "shape": ["batch", WINDOW_N, len(FEATURES)],
        "dtype": "float32",
        "features": list(FEATURES),
        "feature_version": FEATURE_VERSION,
        "window_n": WINDOW_N,
        "rest_row": list(REST_ROW),
        "ratio_clip": list(RATIO_CLIP),
        "domain": domain or {},
    }


OUTPUT_SPEC = {
    "name": OUTPUT_NAME,
    "shape": ["batch"],
    "units": "mm",
    "meaning": "predicted slave displacement of the window's last step",
}


def _session(data: bytes, fixed_dims: dict[str, int] | None = None) -> Any:
    """An onnxruntime session on one thread with full graph optimisation. `fixed_dims`: free
    dimensions fixed to a size, which lets it fold the graph's shape arithmetic; its few fixed
    buffers are then allocated without the memory arena (measured ~1.5 µs a run faster)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3  # its own errors are raised to us; no stderr chatter
    for name, size in (fixed_dims or {}).items():
        opts.add_free_dimension_override_by_name(name, size)
    if fixed_dims:
        opts.enable_cpu_mem_arena = False
    return ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])


class _BoundBatch:
    """A session of the graph with the batch fixed at `n`, its input (`x`, write the windows
    into it) and output (`y`) numpy buffers bound once: `run()` fills `y`."""

    def __init__(self, data: bytes, batch_dim: object, n: int, output_name: str) -> None:
        import onnxruntime as ort

        fixed = {batch_dim: n} if isinstance(batch_dim, str) else {}
        self.session = _session(data, fixed)
        self.x = np.zeros((n, WINDOW_N, len(FEATURES)), dtype=np.float32)
        self.y = np.zeros(n, dtype=np.float32)
        # the OrtValues share the arrays' memory (kept here so they outlive the binding)
        self._bound = (
            ort.OrtValue.ortvalue_from_numpy(self.x),
            ort.OrtValue.ortvalue_from_numpy(self.y),
        )
        io = self.session.io_binding()
        io.bind_ortvalue_input(INPUT_NAME, self._bound[0])
        io.bind_ortvalue_output(output_name, self._bound[1])
        try:  # the binding's own run: the public wrapper's WebGPU-capture checks cost ~3 µs
            run = self.session._sess.run_with_iobinding
            self.run = functools.partial(run, io._iobinding, ort.RunOptions())
        except AttributeError:  # another onnxruntime's internals: its public call
            self.run = functools.partial(self.session.run_with_iobinding, io)


class OnnxModel:
    """A loaded, checked artefact: `predict(windows)` → predicted displacements (mm)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise self._error("no such file")
        try:
            data = self.path.read_bytes()
        except OSError as exc:
            raise self._error(f"cannot read it: {exc.strerror}") from exc
        try:
            self.session = _session(data)
        except Exception as exc:  # onnxruntime raises its own exception types
            raise self._error(
                f"not a valid ONNX model ({type(exc).__name__}: {str(exc)[:200]})"
            ) from exc
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        self._check_meta(meta, data)
        self.metadata = meta
        self.model_id: str = meta["model_id"]
        try:
            self.input_spec: dict[str, Any] = json.loads(meta["input_spec"])
            self.training: dict[str, Any] = json.loads(meta.get("training", "{}"))
        except json.JSONDecodeError as exc:
            raise self._error(f"metadata is not JSON: {exc}") from exc
        self._check_spec()
        inputs = self.session.get_inputs()
        if (
            len(inputs) != 1
            or inputs[0].name != INPUT_NAME
            or list(inputs[0].shape[1:]) != [WINDOW_N, len(FEATURES)]
        ):
            got = [(i.name, i.shape) for i in inputs]
            raise self._error(
                f"graph input {got} is not {INPUT_NAME}[batch, {WINDOW_N}, {len(FEATURES)}]"
            )
        domain = self.input_spec.get("domain") or {}
        self.domain = {k: (float(v[0]), float(v[1])) for k, v in domain.items()}
        #: per input `in_domain` checks: the domain widened by its margin (infinite if none)
        self._within = tuple(self._widened(name) for name in DOMAIN_INPUTS)
        output = self.session.get_outputs()[0].name
        try:
            self._one = _BoundBatch(data, inputs[0].shape[0], 1, output)
            self._two = _BoundBatch(data, inputs[0].shape[0], 2, output)
        except Exception as exc:  # onnxruntime raises its own exception types
            raise self._error(
                f"cannot run it one or two windows at a time ({type(exc).__name__})"
            ) from exc
        #: the bound inputs `predict_one` and `predict_two` read: write the windows into them
        self.window_one = self._one.x
        self.window_two = self._two.x
        # one inference proves the graph runs and returns one value per window
        probe_x = np.asarray([[REST_ROW] * WINDOW_N] * 2, dtype=np.float32)
        probe_x[1, -1] = (1.0, 1.0, 1.0)
        probe = self.predict(probe_x)
        if probe.shape != (2,) or not np.all(np.isfinite(probe)):
            raise self._error(f"graph output has shape {probe.shape} (or is not finite)")
        self.window_one[0] = probe_x[0]
        self.window_two[...] = probe_x
        if self.predict_one() != probe[0] or self.predict_two() != (probe[0], probe[1]):
            raise self._error("its one- or two-window session disagrees with the batched one")

    def _error(self, reason: str) -> ValueError:
        return ValueError(f"compensation model {self.path}: {reason}")

    def _check_meta(self, meta: dict[str, str], data: bytes) -> None:
        if meta.get("rcs_format") != ARTEFACT_FORMAT:
            raise self._error(
                f"format {meta.get('rcs_format')!r} is not {ARTEFACT_FORMAT!r} "
                "(export it with `rcs train`)"
            )
        for key in ("model_id", "input_spec"):
            if key not in meta:
                raise self._error(f"metadata has no {key!r}")
        model_id = meta["model_id"]
        if not MODEL_ID_RE.match(model_id):
            raise self._error(f"model id {model_id!r} is not <gru|lstm>-<12 hex digits>")
        try:
            digest = content_digest(data, model_id)
        except ValueError as exc:
            raise self._error(str(exc)) from exc
        if not model_id.endswith("-" + digest[:12]):
            raise self._error(
                f"model id {model_id!r} does not match the file's content "
                f"hash {digest[:12]} (the file was modified or damaged)"
            )

    def _check_spec(self) -> None:
        spec = self.input_spec
        want = input_spec()
        for key in ("features", "feature_version", "window_n", "rest_row", "ratio_clip"):
            if spec.get(key) != want[key]:
                raise self._error(
                    f"input spec {key}={spec.get(key)!r}, the slave computes {want[key]!r}"
                )

    def predict(self, windows: np.ndarray) -> np.ndarray:
        out = self.session.run(None, {INPUT_NAME: np.ascontiguousarray(windows, np.float32)})[0]
        return np.asarray(out, dtype=float).reshape(-1)

    def predict_one(self) -> float:
        """The prediction (mm) for the window in `window_one`: `predict` of that one window."""
        self._one.run()
        return float(self._one.y[0])

    def predict_two(self) -> tuple[float, float]:
        """The predictions (mm) for the two windows in `window_two`, in one run (≈ 2 µs more
        than one window): `predict` of those windows."""
        self._two.run()
        y = self._two.y
        return float(y[0]), float(y[1])

    def _widened(self, name: str) -> tuple[float, float]:
        lo_hi = self.domain.get(name)
        if lo_hi is None:
            return -math.inf, math.inf
        lo, hi = lo_hi
        margin = DOMAIN_MARGIN * (hi - lo)
        return lo - margin, hi + margin

    def in_domain(self, u_mm: float, v_mm_s: float) -> bool:
        """Whether a step lies inside what the model was trained on, with a margin of
        `DOMAIN_MARGIN` of each range (a learned model says nothing outside it: the
        compensator passes such a step through unchanged)."""
        (u_lo, u_hi), (v_lo, v_hi) = self._within
        return u_lo <= u_mm <= u_hi and v_lo <= v_mm_s <= v_hi
