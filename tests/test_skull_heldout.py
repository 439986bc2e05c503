"""The committed skull regressor must keep beating the mean skull, and tie ridge or better, on held-out
subjects; the decoder's skin clearance keeps every predicted skull inside its face.

Uses only committed files: export/checkpoints/skull_*.safetensors, the default bundle's ONNX models,
and tests/data/skull_heldout_small.npz (the first 40 test-split subjects: face shape coefficients,
sex, their true skull PCA coefficients and the ridge baseline's prediction, written by
cranio_export.skull.train).
"""
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from cranio_export.skull.train import DECODER_CKPT, REGRESSOR_CKPT, decoder_from_arrays, load_decoder_arrays, load_regressor

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO / "sdk" / "cranio" / "models" / "default"
CKPT = REPO / "export" / "checkpoints"


@pytest.fixture(scope="module")
def heldout():
    with np.load(REPO / "tests" / "data" / "skull_heldout_small.npz") as z:
        return {k: z[k] for k in z.files}


def _sess(name):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(DEFAULT / f"{name}.onnx"), so, providers=["CPUExecutionProvider"])


def _rms_mm(pred_vertices, true_vertices):
    return float(np.sqrt(((pred_vertices - true_vertices) ** 2).sum(-1).mean()))


def test_bundle_regressor_beats_mean_skull_and_ridge_in_mm(heldout):
    n = len(heldout["shape"])
    reg, dec = _sess("skull_regressor"), _sess("skull_decoder")
    jaw = np.zeros((n, 1), np.float32)
    pred = reg.run(None, {"shape": heldout["shape"], "sex": heldout["sex"].reshape(-1, 1)})[0]
    # Every row through the shipped decoder, skin clearance included, with the subjects' face shapes.
    decode = lambda c: dec.run(None, {"skull_coeffs": c.astype(np.float32), "jaw": jaw,  # noqa: E731
                                      "shape": heldout["shape"]})[0].astype(np.float64)
    true_v = decode(heldout["skull_coeffs"])
    err = {"mlp": _rms_mm(decode(pred), true_v), "mean": _rms_mm(decode(np.zeros_like(pred)), true_v),
           "ridge": _rms_mm(decode(heldout["ridge_coeffs"]), true_v)}
    assert err["mlp"] < 0.8 * err["mean"], err
    # On the synthetic population face -> skull is linear (Gaussian shape models, smooth warps): the
    # residual MLP starts at the best linear map and ties it (measured on these 40: 2.266 vs 2.263 mm;
    # benchmarks/results/skull_eval.md). It must not fall behind ridge by more than 1 %.
    assert err["mlp"] < 1.01 * err["ridge"], err
    # Unknown sex still beats the mean skull.
    unk = reg.run(None, {"shape": heldout["shape"], "sex": np.full((n, 1), 0.5, np.float32)})[0]
    assert _rms_mm(decode(unk), true_v) < err["mean"]


def test_committed_checkpoints_match_bundle_models_torch_vs_onnx(heldout):
    reg = load_regressor(CKPT / REGRESSOR_CKPT)
    dec = decoder_from_arrays(load_decoder_arrays(CKPT / DECODER_CKPT))
    s, x = heldout["shape"][:7], heldout["sex"][:7].reshape(-1, 1)
    with torch.no_grad():
        c_t = reg(torch.from_numpy(s), torch.from_numpy(x)).numpy()
    c_o = _sess("skull_regressor").run(None, {"shape": s, "sex": x})[0]
    assert np.abs(c_t - c_o).max() <= 1e-5
    jaw = np.linspace(0, 0.4, 7, dtype=np.float32).reshape(-1, 1)
    with torch.no_grad():
        v_t = dec(torch.from_numpy(c_o), torch.from_numpy(jaw), torch.from_numpy(s)).numpy()
    v_o = _sess("skull_decoder").run(None, {"skull_coeffs": c_o, "jaw": jaw, "shape": s})[0]
    # float32 linear part (issue #13): torch and ONNX Runtime may differ by 2 float32 ulps of the
    # largest coordinate (tests/test_skull_decoder.py)
    assert v_o.shape == v_t.shape and np.abs(v_t - v_o).max() <= 2 * np.spacing(np.float32(np.abs(v_t).max()))


def test_skin_clearance_leaves_no_bone_outside_the_face(heldout):
    """Held-out subjects from their true face shapes: before the clearance some skulls poke through the
    skin, after it none does, judged by the same rule as the anatomy
    build (cranio_export.skull.metrics.skin_penetration); bone away from the skin does not move."""
    from cranio.bundle import Bundle
    from cranio_export.skull.decoder import decode_numpy
    from cranio_export.skull.metrics import skin_penetration

    n = len(heldout["shape"])
    s, jaw = heldout["shape"], np.zeros((n, 1), np.float32)
    c = _sess("skull_regressor").run(None, {"shape": s, "sex": heldout["sex"].reshape(-1, 1)})[0]
    cleared = _sess("skull_decoder").run(None, {"skull_coeffs": c, "jaw": jaw, "shape": s})[0].astype(np.float64)
    d = load_decoder_arrays(CKPT / DECODER_CKPT)
    raw = decode_numpy(d["mean"], d["basis"], np.ones(len(d["basis"])), d["parts"], d["jaw_hinge"], c)
    a = Bundle.load(DEFAULT).arrays
    faces = a["face_mean"][None].astype(np.float64) + np.einsum(
        "nk,kvc->nvc", s.astype(np.float64), a["face_shape_basis"].astype(np.float64))
    before = [skin_penetration(raw[i], faces[i], a["face_faces"]) for i in range(n)]
    after = [skin_penetration(cleared[i], faces[i], a["face_faces"]) for i in range(n)]
    assert sum(p["penetrating"] > 0 for p in before) > 0  # the check has something to catch
    assert [p["penetrating"] for p in after] == [0] * n, [p["max_depth"] for p in after]
    moved = np.linalg.norm(cleared - raw, axis=-1)
    risk = np.zeros(raw.shape[1], bool)
    risk[d["clear_risk_ids"].astype(np.int64)] = True
    assert moved[:, ~risk].max() < 1e-3  # float32 rounding only: bone away from the skin stays put
    assert 0.1 < moved.max() < 5.0
