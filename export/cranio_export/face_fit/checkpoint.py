"""Committed face-fit checkpoints (safetensors, no pickle): face model arrays + closed-form config,
and the regressor weights + config. Enough to rebuild both fits and re-check parity without retraining."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .closed_form import ClosedFormConfig, ClosedFormFit
from .face_model_arrays import REQUIRED_KEYS, FaceModelArrays
from .regressor import FaceFitRegressor, RegressorConfig

CHECKPOINT_DIR = Path(__file__).resolve().parents[2] / "checkpoints"
FACE_MODEL_FILE = "face_fit_face_model.safetensors"
REGRESSOR_FILE = "face_fit_regressor.safetensors"


@dataclass
class FaceFitCheckpoint:
    arrays: FaceModelArrays
    normals: np.ndarray | None
    test_identities: np.ndarray | None     # test-split shape coefficients (held out from training)
    closed_form: ClosedFormFit
    learned: FaceFitRegressor


def load(folder: str | Path = CHECKPOINT_DIR) -> FaceFitCheckpoint:
    from safetensors import safe_open

    folder = Path(folder)
    paths = [folder / FACE_MODEL_FILE, folder / REGRESSOR_FILE]
    for p in paths:
        if not p.is_file():
            raise FileNotFoundError(f"{p}: face-fit checkpoint missing (python -m cranio_export.face_fit.train)")
    with safe_open(str(paths[0]), framework="np") as f:
        meta = f.metadata() or {}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    arrays = FaceModelArrays.from_mapping({k: tensors[k] for k in REQUIRED_KEYS if k in tensors}, str(paths[0]))
    if "closed_form_config" not in meta:
        raise KeyError(f"{paths[0]}: metadata lacks 'closed_form_config'")
    closed = ClosedFormFit(arrays, ClosedFormConfig(**json.loads(meta["closed_form_config"]))).eval()
    with safe_open(str(paths[1]), framework="pt") as f:
        meta = f.metadata() or {}
        state = {k: f.get_tensor(k) for k in f.keys()}
    if "config" not in meta:
        raise KeyError(f"{paths[1]}: metadata lacks 'config'")
    reg = FaceFitRegressor(RegressorConfig(**json.loads(meta["config"])), arrays)
    reg.load_state_dict(state)
    return FaceFitCheckpoint(arrays, tensors.get("normals"), tensors.get("test_identities"), closed, reg.eval())
