"""Deterministic ONNX export of the skull regressor and decoder, with metadata_props.

Same weights in -> same bytes out (TorchScript exporter, fixed names, no doc strings, no producer
timestamps), which tests/test_skull_parity.py checks by exporting twice.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import torch

from .clearance import CLEARANCE_MM
from .decoder import SkullDecoder
from .regressor import SkullRegressor

OPSET = 17

SKULL_LICENSE = "CC-BY-SA-2.1-JP (derived from BodyParts3D)"
SKULL_CREDIT = ("Skull template: BodyParts3D, (c) The Database Center for Life Science, licensed under CC "
                "Attribution-Share Alike 2.1 Japan. Shape variation from Howells' craniometric data "
                "(W. W. Howells, 1973-1996) and DCP 2.0 mandible summaries. Reference model built from one "
                "real skull and published statistics; not clinically validated.")


def _finish(path: Path, meta: dict[str, str]) -> Path:
    m = onnx.load(str(path))
    del m.metadata_props[:]
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, str(v)
    m.doc_string = ""
    m.producer_name = "cranio_export"
    m.producer_version = "0.1.0"
    onnx.checker.check_model(m, full_check=True)
    onnx.save(m, str(path))
    return path


def export_regressor(model: SkullRegressor, path: str | Path, version: str = "0.1.0",
                     extra_meta: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    k = model.config.num_shape
    args = (torch.zeros(2, k), torch.full((2, 1), 0.5))
    with torch.no_grad():
        torch.onnx.export(model, args, str(path), input_names=["shape", "sex"], output_names=["skull_coeffs"],
                          dynamic_axes={"shape": {0: "N"}, "sex": {0: "N"}, "skull_coeffs": {0: "N"}},
                          opset_version=OPSET, do_constant_folding=True, dynamo=False)
    meta = {
        "name": "skull_regressor",
        "version": version,
        "description": "Residual MLP (AutoSkull-style) on top of a ridge-initialised linear map: face identity "
                       "shape coefficients and sex -> 50 skull PCA coefficients.",
        "inputs": "shape float32 [N,K] face model identity coefficients (~N(0,1)); sex float32 [N,1] "
                  "(1 male, 0 female, 0.5 unknown). Output skull_coeffs float32 [N,50] in units of each "
                  "PCA component's SD.",
        "license": SKULL_LICENSE,
        "credit": SKULL_CREDIT,
        "num_shape": str(k),
        "num_skull_coeffs": str(model.config.num_out),
    }
    meta.update(extra_meta or {})
    return _finish(path, meta)


def export_decoder(decoder: SkullDecoder, path: str | Path, version: str = "0.1.0",
                   extra_meta: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    decoder = decoder.eval()
    args = (torch.zeros(2, decoder.num_coeffs), torch.zeros(2, 1))
    names = ["skull_coeffs", "jaw"]
    if decoder.clearance is not None:
        args += (torch.zeros(2, decoder.num_shape),)
        names.append("shape")
    with torch.no_grad():
        torch.onnx.export(decoder, args, str(path), input_names=names, output_names=["vertices"],
                          dynamic_axes={**{k: {0: "N"} for k in names}, "vertices": {0: "N"}},
                          # No folding: it would store the float64 casts of the basis (twice the bytes).
                          opset_version=OPSET, do_constant_folding=False, dynamo=False)
    h = np.concatenate([decoder.hinge_point.numpy(), decoder.hinge_axis.numpy()])
    meta = {
        "name": "skull_decoder",
        "version": version,
        "description": "Linear skull PCA decoder (mean + basis * sd * coeffs) on the BodyParts3D-derived template "
                       "topology; mandible and lower teeth rotated by the jaw angle about the condylar hinge.",
        "inputs": "skull_coeffs float32 [N,50] (SD units); jaw float32 [N,1] (rad, positive = mouth open)"
                  + ("; shape float32 [N,K] face identity coefficients (the skull is kept "
                     f"{CLEARANCE_MM:g} mm inside that face)" if decoder.clearance is not None else "")
                  + ". Output vertices float32 [N,V,3] mm, head frame (+x subject's left, +y superior, +z anterior, "
                  "origin midpoint of porions).",
        "license": SKULL_LICENSE,
        "credit": SKULL_CREDIT,
        "num_skull_coeffs": str(decoder.num_coeffs),
        "num_vertices": str(decoder.num_vertices),
        "jaw_hinge": ",".join(f"{x:.6f}" for x in h.tolist()),
    }
    if decoder.clearance is not None:
        meta["skin_clearance_mm"] = f"{CLEARANCE_MM:g}"
    meta.update(extra_meta or {})
    return _finish(path, meta)
