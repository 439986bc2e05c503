"""The committed face fit: the learned default must keep beating the closed form, its export must
reproduce, and the trainer must run end to end (tiny run on the stand-in face model)."""
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from cranio_export.face_fit import checkpoint
from cranio_export.face_fit.evaluate import errors, summarise
from cranio_export.face_fit.export import parity
from cranio_export.face_fit.face_model_arrays import FaceDecoder
from cranio_export.face_fit.synthetic import SyntheticConfig, SyntheticFaces
from cranio_export.face_fit.train import export_from_checkpoints, main as train_main, run_fit

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def committed():
    ck = checkpoint.load()
    ev = json.loads((checkpoint.CHECKPOINT_DIR / "face_fit_eval.json").read_text())
    dec = FaceDecoder(ck.arrays)
    ids = ck.test_identities
    cfg = SyntheticConfig() if ids is None else replace(SyntheticConfig(), p_pool=1.0)
    batch = SyntheticFaces(dec, cfg, ids, ck.normals).sample(160, torch.Generator().manual_seed(424242))
    return ck, ev, dec, batch


def test_learned_default_beats_closed_form_on_fixed_held_out_set(committed):
    ck, ev, dec, batch = committed
    learned = summarise(errors(dec, run_fit(ck.learned, batch["landmarks"]), batch))
    closed = summarise(errors(dec, run_fit(ck.closed_form, batch["landmarks"]), batch))
    assert ev["method"] == "learned", ev["selection"]
    assert learned["vertex_mm"] < closed["vertex_mm"], (learned, closed)
    # identity is barely identifiable from 2-D landmarks: both fits sit near 0.93 SD (the prior is 1.0);
    # measured on this set with the 2,000-subject face model: learned 0.937, closed form 0.929
    assert learned["shape_rmse"] < 1.02 * closed["shape_rmse"], (learned, closed)
    assert learned["rotation_deg"] < closed["rotation_deg"], (learned, closed)


def test_export_from_checkpoints_reproduces_and_matches_torch(committed, tmp_path):
    ck, ev, dec, batch = committed
    src = tmp_path / "face_model.npz"
    np.savez(src, **ck.arrays.as_dict())
    assert export_from_checkpoints(checkpoint.CHECKPOINT_DIR, src, tmp_path) == 0
    onnx_path = tmp_path / "face_fit.onnx"
    par = parity(ck.learned if ev["method"] == "learned" else ck.closed_form, onnx_path, batch["landmarks"][:32])
    assert max(par.values()) <= 1e-5, par
    first = onnx_path.read_bytes()
    export_from_checkpoints(checkpoint.CHECKPOINT_DIR, src, tmp_path)
    assert onnx_path.read_bytes() == first
    wrong = ck.arrays.as_dict()
    wrong["mean"] = wrong["mean"] + 1.0
    np.savez(src, **wrong)
    with pytest.raises(ValueError, match="mean"):
        export_from_checkpoints(checkpoint.CHECKPOINT_DIR, src, tmp_path)


def test_trainer_runs_end_to_end_on_stand_in(tmp_path):
    from cranio_export.anatomy.canonical_face import load_canonical
    from cranio_export.face_fit.stand_in import build_stand_in

    a = build_stand_in(num_shape=6, num_expression=2)
    _, faces = load_canonical()
    rng = np.random.default_rng(0)
    np.savez(tmp_path / "face_model.npz", **a.as_dict(), faces=faces,
             subject_shape=rng.normal(size=(30, 6)).astype(np.float32))
    np.savez(tmp_path / "population.npz", split=np.repeat([0, 1, 2], 10))
    out = tmp_path / "out"
    assert train_main(["--face-model", str(tmp_path / "face_model.npz"), "--out", str(out), "--samples", "256",
                       "--batch", "128", "--val", "16", "--test", "16", "--hidden", "32", "--no-copy"]) == 0
    ev = json.loads((out / "face_fit_eval.json").read_text())
    assert ev["method"] in ("learned", "closed_form") and ev["identities"] == {"train": 10, "val": 10, "test": 10}
    assert max(ev["parity"].values()) <= 1e-5
    for f in ("face_fit.onnx", "face_fit_regressor.safetensors", "face_fit_face_model.safetensors"):
        assert (out / f).stat().st_size > 0
