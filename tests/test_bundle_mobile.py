"""Mobile reductions: float16 / int8 weight storage keep the graph's contract and its numbers close."""
import numpy as np
import onnx
import onnxruntime as ort
import torch

from cranio_export.mobile import convert_to_ort, fp16_weights, int8_weights
from cranio_export.skull.decoder import SkullDecoder
from cranio_export.skull.onnx_export import export_decoder, export_regressor
from cranio_export.skull.regressor import RegressorConfig, SkullRegressor

torch.set_num_threads(1)


def _run(path, feeds):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, feeds)[0]


def _decoder(tmp_path):
    rng = np.random.default_rng(0)
    v = 300
    mean = rng.normal(size=(v, 3)) * 60
    q, _ = np.linalg.qr(rng.normal(size=(v * 3, 50)))
    parts = (np.arange(v) % 4).astype(np.uint8)
    dec = SkullDecoder.from_pca(mean, q.T.reshape(50, v, 3), np.linspace(400, 20, 50), parts, [[0, -10, 5], [1, 0, 0]])
    return export_decoder(dec, tmp_path / "skull_decoder.onnx")


def test_fp16_weights_halve_mlp_storage_and_keep_outputs(tmp_path):
    torch.manual_seed(0)
    reg = SkullRegressor(RegressorConfig(num_shape=20, hidden=64, blocks=2))
    src = export_regressor(reg, tmp_path / "r.onnx")
    m16, n = fp16_weights(onnx.load(str(src)))
    assert n >= 5
    p16 = tmp_path / "r16.onnx"
    onnx.save(m16, str(p16))
    assert p16.stat().st_size < 0.65 * src.stat().st_size
    feeds = {"shape": np.random.default_rng(1).normal(size=(4, 20)).astype(np.float32),
             "sex": np.full((4, 1), 0.5, np.float32)}
    a, b = _run(src, feeds), _run(p16, feeds)
    assert b.dtype == np.float32 and 0 < np.abs(a - b).max() < 1e-2


def test_int8_basis_and_ort_conversion_keep_decoder_within_a_fraction_of_a_mm(tmp_path):
    src = _decoder(tmp_path)
    m8, n = int8_weights(onnx.load(str(src)), min_elems=1000)
    assert n == 1  # only the PCA basis
    d = tmp_path / "int8"
    d.mkdir()
    onnx.save(m8, str(d / "skull_decoder.onnx"))
    assert (d / "skull_decoder.onnx").stat().st_size < 0.65 * src.stat().st_size
    out = convert_to_ort(d, tmp_path / "ort", "disable")
    assert out["skull_decoder"].suffix == ".ort"
    rng = np.random.default_rng(2)
    feeds = {"skull_coeffs": rng.normal(size=(3, 50)).astype(np.float32), "jaw": np.zeros((3, 1), np.float32)}
    a, b = _run(src, feeds), _run(out["skull_decoder"], feeds)
    assert a.shape == b.shape == (3, 300, 3)
    # Rounding to the nearest of 255 levels per component: |error| <= sum_k |c_k| * step_k / 2.
    basis = onnx.numpy_helper.to_array([i for i in onnx.load(str(src)).graph.initializer if i.name == "basis"][0])
    step = np.abs(basis.astype(np.float64)).max(1) / 127.0
    bound = (np.abs(feeds["skull_coeffs"]) @ step / 2)[:, None, None] + 1e-4
    err = np.abs(a.astype(np.float64) - b)
    assert err.max() > 0 and np.all(err <= bound)
