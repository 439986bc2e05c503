"""cranio_export.person_model.alias: a re-exported face_fit with bitwise the same outputs takes the measured
multi-view error model of the graph it replaces; one whose outputs differ is refused."""
from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest

from cranio_export.person_model import DATA_DIR, alias

REPO = Path(__file__).resolve().parents[1]
FACE_FIT = REPO / "sdk" / "cranio" / "models" / "default" / "face_fit.onnx"


def _landmarks(n: int = 40) -> np.ndarray:
    mean = np.fromfile(REPO / "sdk" / "cranio" / "models" / "default" / "face_mean.f32", np.float32).reshape(468, 3)
    rng = np.random.default_rng(3)
    lm = mean[None] * rng.uniform(2, 4, (n, 1, 1)) * np.array([1, -1, -1], np.float32) + [256, 256, 0]
    return (lm + rng.normal(0, 1.0, lm.shape)).astype(np.float32)


def test_alias_takes_the_model_only_for_the_same_outputs(tmp_path):
    sha = hashlib.sha256(FACE_FIT.read_bytes()).hexdigest()
    src = DATA_DIR / f"{sha[:16]}.npz"
    if not src.is_file():
        pytest.skip(f"no error model for the shipped face_fit in {DATA_DIR}")
    data = tmp_path / "person_data"
    data.mkdir()
    shutil.copy(src, data / src.name)
    m = onnx.load(str(FACE_FIT))
    m.producer_version = "re-exported"  # other bytes, the same graph
    same = tmp_path / "same.onnx"
    onnx.save(m, str(same))
    out = alias(FACE_FIT, same, _landmarks(), log=lambda s: None, data_dir=data)
    new_sha = hashlib.sha256(same.read_bytes()).hexdigest()
    assert out == data / f"{new_sha[:16]}.npz"
    with np.load(src) as a, np.load(out) as b:
        assert str(b["face_fit_sha256"]) == new_sha and str(b["aliased_from"]) == sha
        assert float(b["aliased_max_rel_diff"]) == 0.0
        for k in a.files:
            if k != "face_fit_sha256" and not k.startswith("aliased_"):  # the shipped model may be an alias itself
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # a graph whose outputs differ: the scale output doubled
    scale = next(o.name for o in m.graph.output if o.name == "scale")
    for node in m.graph.node:
        node.output[:] = [f"{o}_raw" if o == scale else o for o in node.output]
    two = onnx.helper.make_tensor("two", onnx.TensorProto.FLOAT, [], [2.0])
    m.graph.initializer.append(two)
    m.graph.node.append(onnx.helper.make_node("Mul", [f"{scale}_raw", "two"], [scale]))
    other = tmp_path / "other.onnx"
    onnx.save(m, str(other))
    with pytest.raises(RuntimeError, match="outputs differ"):
        alias(FACE_FIT, other, _landmarks(), log=lambda s: None, data_dir=data)
    with pytest.raises(RuntimeError, match="outputs differ"):  # scale doubled: far outside any rounding tolerance
        alias(FACE_FIT, other, _landmarks(), log=lambda s: None, data_dir=data, max_rel=1e-5)
    assert sorted(p.name for p in data.iterdir()) == sorted([src.name, out.name])
