"""Hostile compensation models for the chaos suite: valid artefacts (format, id, features, a
graph that runs) whose predictions would walk the carriage away from the command, so that the
slave's validation on upload and activation has something real to refuse."""

from __future__ import annotations

import json

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from slave_daemon.compensation.onnx import DEFAULT_MODEL, INPUT_NAME, OUTPUT_NAME
from tools.training.export import sign


def constant_model(predicted_mm: float = 0.0, label: str = "chaos: constant") -> tuple[bytes, str]:
    """An artefact whose graph predicts `predicted_mm` whatever the step: at 0 the carriage
    "never moves", so every inversion asks for the whole bound. Returns (bytes, model id)."""
    shipped = onnx.load(str(DEFAULT_MODEL))
    x = shipped.graph.input[0]
    zero = numpy_helper.from_array(np.zeros((1,), np.float32), "zero")
    const = numpy_helper.from_array(np.asarray([predicted_mm], np.float32), "const")
    axes = numpy_helper.from_array(np.asarray([1, 2], np.int64), "axes")
    nodes = [
        helper.make_node("Mul", [INPUT_NAME, "zero"], ["x0"]),
        helper.make_node("ReduceSum", ["x0", "axes"], ["s"], keepdims=0),
        helper.make_node("Add", ["s", "const"], [OUTPUT_NAME]),
    ]
    y = helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["batch"])
    graph = helper.make_graph(nodes, "chaos_constant", [x], [y], [zero, const, axes])
    model = helper.make_model(graph, opset_imports=list(shipped.opset_import))
    model.ir_version = shipped.ir_version
    meta = {p.key: p.value for p in shipped.metadata_props}
    training = json.loads(meta.get("training", "{}"))
    training["label"] = label
    meta["training"] = json.dumps(training, sort_keys=True)
    return sign(model, meta, "gru")
