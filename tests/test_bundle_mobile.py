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


def _detector_feeds():
    import cv2

    from cranio_export.mobile import REPO

    photos = sorted((REPO / "tests" / "fixtures" / "photos").glob("*.png"))
    return [{"image": cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB), "score_threshold": np.array([0.5], np.float32)}
            for p in photos]


def test_compact_names_and_prefold_keep_contract_and_numbers_and_shrink_the_ort(tmp_path):
    from cranio_export.mobile import REPO, compact_names, prefold

    src = REPO / "sdk" / "cranio" / "models" / "default" / "detector.onnx"
    m = onnx.load(str(src))
    c = compact_names(prefold(m))
    assert [i.name for i in c.graph.input] == [i.name for i in m.graph.input]
    assert [o.name for o in c.graph.output] == [o.name for o in m.graph.output]
    assert {(p.key, p.value) for p in c.metadata_props} == {(p.key, p.value) for p in m.metadata_props}
    assert len(c.graph.node) < len(m.graph.node) and not c.graph.value_info
    assert all(not n.name for n in c.graph.node) and max(len(i.name) for i in c.graph.initializer) <= 4
    for sub, model in (("a", m), ("b", c)):
        (tmp_path / sub).mkdir()
        onnx.save(model, str(tmp_path / sub / "detector.onnx"))
    ra = convert_to_ort(tmp_path / "a", tmp_path / "oa", "disable")["detector"]
    rb = convert_to_ort(tmp_path / "b", tmp_path / "ob", "disable")["detector"]
    assert rb.stat().st_size < ra.stat().st_size
    sa = ort.InferenceSession(str(src), providers=["CPUExecutionProvider"])
    sb = ort.InferenceSession(str(rb), providers=["CPUExecutionProvider"])
    for f in _detector_feeds():
        for x, y in zip(sa.run(None, f), sb.run(None, f)):
            assert x.shape == y.shape and np.allclose(x, y, rtol=1e-5, atol=1e-4)  # float32 reassociation only


def test_mixed_int8_picks_kernels_within_the_margin_and_adds_no_nodes(tmp_path):
    from cranio_export.mobile import MIXED_MARGIN, TOLERANCE, mixed_candidates, mixed_int8

    torch.manual_seed(0)
    src = export_regressor(SkullRegressor(RegressorConfig(num_shape=20, hidden=64, blocks=3)), tmp_path / "r.onnx")
    m16, _ = fp16_weights(onnx.load(str(src)))
    rng = np.random.default_rng(3)
    feeds = [{"shape": rng.normal(size=(16, 20)).astype(np.float32), "sex": np.full((16, 1), 0.5, np.float32)}]
    tol = TOLERANCE["skull_regressor"]
    sel, n = mixed_int8(m16, src, feeds, tol, log=lambda *_: None)
    assert 0 < n <= len(mixed_candidates(m16))
    assert len(sel.graph.node) == len(m16.graph.node)  # each Cast became the DequantizeLinear
    assert sum(i.data_type == onnx.TensorProto.INT8 for i in sel.graph.initializer) == 2 * n  # q and zero point
    p = tmp_path / "sel.onnx"
    onnx.save(sel, str(p))
    d = np.abs(_run(src, feeds[0]).astype(np.float64) - _run(p, feeds[0])).max()
    assert 0 < d <= MIXED_MARGIN * tol["skull_coeffs"]


def test_mixed_int8_leaves_kernels_the_reference_inputs_do_not_measure():
    from cranio_export.mobile import REPO, TOLERANCE, mixed_int8

    # On the two photo fixtures (mid-sized faces) the detector's large-anchor branch decides nothing, and
    # the kernels that do decide move the outputs beyond the margin: nothing is quantised.
    src = REPO / "sdk" / "cranio" / "models" / "default" / "detector.onnx"
    m16, _ = fp16_weights(onnx.load(str(src)))
    sel, n = mixed_int8(m16, src, _detector_feeds(), TOLERANCE["detector"], log=lambda *_: None)
    assert n == 0 and sel is m16
