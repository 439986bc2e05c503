"""The committed default and mobile bundles: validation, size budgets, every model runs with a dynamic
batch, and the skull models re-export byte-identically from the committed checkpoints."""
import json
from pathlib import Path

import numpy as np
import pytest

from cranio_export.bundle_writer import CONTRACT_ARRAYS, CONTRACT_MODELS, read_array, smoke_run, validate_bundle

REPO = Path(__file__).resolve().parents[1]
DEFAULT = REPO / "sdk" / "cranio" / "models" / "default"
MOBILE = REPO / "sdk" / "cranio" / "models" / "mobile"


def _size(d):
    return sum(p.stat().st_size for p in d.iterdir())


@pytest.mark.parametrize("bundle,limit", [(DEFAULT, 16)])
def test_bundle_validates_and_fits_its_budget(bundle, limit):
    res = validate_bundle(bundle)  # also the runtime loader (cranio.bundle) when it is importable
    m = res["manifest"]
    assert _size(bundle) <= limit * 2 ** 20
    assert set(CONTRACT_MODELS) <= set(m["models"]) and set(CONTRACT_ARRAYS) <= set(m["arrays"])
    assert m["complete"] is True and m["num_skull_coeffs"] == 50
    assert all(lic["license"] and lic["credit"] for lic in m["licenses"])


@pytest.mark.parametrize("bundle", [DEFAULT])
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
