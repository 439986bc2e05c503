"""ONNX export of a face fit (closed form or learned) under the contract's names, with metadata."""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

OUTPUT_NAMES = ("shape", "expression", "jaw", "rotation", "translation", "scale")
OPSET = 17
LICENSE = ("Apache-2.0 (code); face model arrays and training data derived from the cranio synthetic "
           "population built on BodyParts3D (CC BY-SA 2.1 JP) and the MediaPipe canonical face mesh "
           "(Apache-2.0)")
CREDIT = ("BodyParts3D, (c) The Database Center for Life Science, licensed under CC Attribution-Share "
          "Alike 2.1 Japan; MediaPipe canonical face model (c) Google LLC, Apache-2.0")
INPUTS_DOC = ("landmarks float32 [N,468,3]: MediaPipe Face Mesh landmarks in image pixels (origin at the "
              "top-left corner of the top-left pixel, x right, y down; z = relative depth in the same "
              "pixel scale, smaller = closer). NaN rows mark dropped points and are ignored. Outputs: "
              "weak-perspective pose p = scale * R(rotation) @ X_head + translation (OpenCV camera, "
              "axis-angle head->camera, px, px/mm); shape/expression coefficients and jaw opening (rad).")


class FaceFitGraph(nn.Module):
    """Contract I/O: landmarks -> (shape, expression, jaw, rotation, translation, scale)."""

    def __init__(self, fitter: nn.Module):
        super().__init__()
        self.fitter = fitter

    def forward(self, landmarks: torch.Tensor):
        out = self.fitter(landmarks)
        return tuple(out[k] for k in OUTPUT_NAMES)


def onnx_bytes(fitter: nn.Module, metadata: dict[str, str]) -> bytes:
    graph = FaceFitGraph(fitter).eval()
    example = torch.zeros(2, 468, 3)
    example[..., 0] = torch.linspace(100, 300, 468)  # a non-degenerate trace input
    example[..., 1] = torch.linspace(0, 1, 468).sin() * 200 + 200
    example[..., 2] = torch.linspace(0, 1, 468).cos() * 30
    buf = io.BytesIO()
    with torch.no_grad():
        shapes = [tuple(o.shape) for o in graph(example)]
        torch.onnx.export(graph, (example,), buf, dynamo=False, opset_version=OPSET,
                          input_names=["landmarks"], output_names=list(OUTPUT_NAMES),
                          dynamic_axes={"landmarks": {0: "N"}, **{k: {0: "N"} for k in OUTPUT_NAMES}},
                          do_constant_folding=True)
    model = onnx.load_from_string(buf.getvalue())
    for out, shape in zip(model.graph.output, shapes):  # the exporter names fixed dims after ops ("Mulrotation_dim_1")
        for d, size in zip(out.type.tensor_type.shape.dim[1:], shape[1:]):
            d.Clear()
            d.dim_value = size
    del model.metadata_props[:]
    for k, v in sorted(metadata.items()):
        p = model.metadata_props.add()
        p.key, p.value = k, v if isinstance(v, str) else json.dumps(v, sort_keys=True)
    model.producer_name = "cranio_export.face_fit"
    onnx.checker.check_model(model)
    return model.SerializeToString()


def base_metadata(num_shape: int, num_expression: int, method: str, description: str) -> dict[str, str]:
    return {"name": "face_fit", "version": "0.1.0", "description": description, "inputs": INPUTS_DOC,
            "license": LICENSE, "credit": CREDIT, "num_shape": str(num_shape),
            "num_expression": str(num_expression), "num_vertices": "468", "method": method}


def export(fitter: nn.Module, path: str | Path, metadata: dict[str, str]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(onnx_bytes(fitter, metadata))
    return path


def run_onnx(path_or_bytes, landmarks: np.ndarray, threads: int = 1) -> dict[str, np.ndarray]:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    src = str(path_or_bytes) if isinstance(path_or_bytes, (str, Path)) else path_or_bytes
    sess = ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])
    outs = sess.run(list(OUTPUT_NAMES), {"landmarks": np.ascontiguousarray(landmarks, dtype=np.float32)})
    return dict(zip(OUTPUT_NAMES, outs))


def parity(fitter: nn.Module, onnx_model, landmarks: torch.Tensor) -> dict[str, float]:
    """Max |torch - onnx| per output, divided by max(1, max |torch|) of that output."""
    with torch.no_grad():
        ref = FaceFitGraph(fitter).eval()(landmarks)
    got = run_onnx(onnx_model, landmarks.numpy())
    out = {}
    for name, r in zip(OUTPUT_NAMES, ref):
        r = r.numpy()
        out[name] = float(np.abs(r - got[name]).max() / max(1.0, float(np.abs(r).max()))) if r.size else 0.0
    return out
