"""The committed default and mobile bundles: validation, size budgets, every model runs with a dynamic
batch, and the skull models re-export byte-identically from the committed checkpoints."""
import json
from pathlib import Path

import numpy as np
import pytest

from cranio_export.bundle_writer import CONTRACT_ARRAYS, CONTRACT_MODELS, smoke_run, validate_bundle

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO / "sdk" / "cranio" / "models" / "default"
MOBILE = REPO / "sdk" / "cranio" / "models" / "mobile"


def _size(d):
    return sum(p.stat().st_size for p in d.iterdir())


# default: 14.2 MiB of the photo pipeline + 5.0 MiB of the optional attention mesh (#11, refine_landmarks)
@pytest.mark.parametrize("bundle,limit", [(DEFAULT, 20), (MOBILE, 8)])
def test_bundle_validates_and_fits_its_budget(bundle, limit):
    res = validate_bundle(bundle)  # also the runtime loader (cranio.bundle) when it is importable
    m = res["manifest"]
    assert _size(bundle) <= limit * 2 ** 20
    omitted = set(m.get("omitted", {}))
    # landmarker_attention (#11): bundles built before it lack it; test_detector_flags.py
    # test_default_bundle_ships_the_attention_mesh checks the rebuilt ones
    assert set(CONTRACT_MODELS) - omitted - set(m["models"]) <= {"landmarker_attention"}
    assert set(CONTRACT_ARRAYS) <= set(m["arrays"])
    assert m["complete"] is True and m["num_skull_coeffs"] == 50
    assert all(lic["license"] and lic["credit"] for lic in m["licenses"])


def test_mobile_bundle_is_ort_and_says_what_it_left_out():
    m = json.loads((MOBILE / "manifest.json").read_text())
    assert all(md["file"].endswith(".ort") for md in m["models"].values())
    assert set(m["omitted"]) - {"landmarker_attention"} == {"detector_full"} and "detector_full" not in m["models"]
    assert not set(m["omitted"]) & set(m["models"])
    assert (MOBILE / "required_operators.config").is_file()


def test_mobile_bundle_predicts_like_the_default_one():
    # the whole photo pipeline with both bundles: fp16/int8 weights move the skull by a fraction of a mm
    import cranio

    photo = REPO / "tests" / "fixtures" / "photos" / "astronaut.png"
    a = cranio.Predictor.from_bundle(DEFAULT).predict(str(photo))
    b = cranio.Predictor.from_bundle(MOBILE).predict(str(photo))
    assert len(a) == len(b) == 1
    assert np.abs(a[0].landmarks - b[0].landmarks).max() < 0.1
    assert np.linalg.norm(a[0].skull.vertices - b[0].skull.vertices, axis=1).max() < 0.5
    with pytest.raises(Exception, match="detector_full"):
        cranio.Predictor.from_bundle(MOBILE, full_range=True)


@pytest.mark.parametrize("bundle", [DEFAULT, MOBILE])
def test_every_model_runs_with_batch_1_and_3(bundle):
    shapes = smoke_run(bundle, batches=(1, 3))
    m = json.loads((bundle / "manifest.json").read_text())
    assert {k for k, _ in shapes} == set(m["models"])
    v = m["num_skull_vertices"]
    assert shapes[("skull_decoder", 3)] == [(3, v, 3)] and shapes[("skull_regressor", 1)] == [(1, 50)]


def test_skull_models_reexport_from_checkpoints_byte_identical(tmp_path):
    from cranio_export.skull.train import export_from_checkpoints

    out = export_from_checkpoints(REPO / "export" / "checkpoints", tmp_path)
    for key, p in out.items():
        assert p.read_bytes() == (DEFAULT / f"{key}.onnx").read_bytes(), key
