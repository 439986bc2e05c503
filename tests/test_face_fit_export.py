"""face_fit.onnx: contract I/O, torch <-> ONNX parity, dynamic batch, NaN handling, deterministic export."""
import numpy as np
import onnx
import pytest
import torch

from cranio_export.face_fit.closed_form import ClosedFormConfig, ClosedFormFit
from cranio_export.face_fit.export import OUTPUT_NAMES, base_metadata, onnx_bytes, parity, run_onnx
from cranio_export.face_fit.face_model_arrays import FaceDecoder
from cranio_export.face_fit.regressor import FaceFitRegressor, RegressorConfig
from cranio_export.face_fit.stand_in import build_stand_in
from cranio_export.face_fit.synthetic import SyntheticConfig, SyntheticFaces

torch.set_num_threads(1)
TOL = 1e-5  # max |torch - onnx| / max(1, max |torch output|), per output


@pytest.fixture(scope="module")
def setup():
    arrays = build_stand_in(num_shape=10, num_expression=4)
    dec = FaceDecoder(arrays)
    batch = SyntheticFaces(dec, SyntheticConfig(p_drop=0.5)).sample(24, torch.Generator().manual_seed(5))
    torch.manual_seed(0)
    reg = FaceFitRegressor(RegressorConfig(10, 4, hidden=64, layers=2), arrays).eval()
    with torch.no_grad():  # a non-trivial head so parity covers every output path
        reg.head.weight.normal_(0, 0.01)
    closed = ClosedFormFit(arrays, ClosedFormConfig(rounds=2, cg_steps=4)).eval()
    fitters = {"learned": reg, "closed_form": closed}
    exported = {m: onnx_bytes(f, base_metadata(10, 4, m, "test")) for m, f in fitters.items()}
    return arrays, batch, fitters, exported


@pytest.mark.parametrize("method", ["learned", "closed_form"])
def test_parity_dynamic_batch_and_metadata(setup, method):
    arrays, batch, fitters, exported = setup
    fitter = fitters[method]
    model_bytes = exported[method]
    m = onnx.load_from_string(model_bytes)
    props = {p.key: p.value for p in m.metadata_props}
    for key in ("name", "version", "description", "inputs", "license", "credit", "num_shape",
                "num_expression", "method"):
        assert props.get(key), key
    assert props["name"] == "face_fit" and props["num_shape"] == "10"
    assert [i.name for i in m.graph.input] == ["landmarks"]
    assert [o.name for o in m.graph.output] == list(OUTPUT_NAMES)
    lm = batch["landmarks"]
    assert torch.isnan(lm).any()  # dropped points are part of the parity check
    for n in (1, 7, 24):
        par = parity(fitter, model_bytes, lm[:n])
        assert max(par.values()) <= TOL, par
    got = run_onnx(model_bytes, lm[:5].numpy())
    shapes = {k: v.shape for k, v in got.items()}
    assert shapes == {"shape": (5, 10), "expression": (5, 4), "jaw": (5, 1), "rotation": (5, 3),
                      "translation": (5, 3), "scale": (5, 1)}
    assert all(np.isfinite(v).all() for v in got.values())


@pytest.mark.parametrize("method", ["learned", "closed_form"])
def test_export_is_deterministic(setup, method):
    arrays, _, fitters, exported = setup
    meta = base_metadata(arrays.num_shape, arrays.num_expression, method, "test")
    assert onnx_bytes(fitters[method], meta) == exported[method]


def _polar_reference(x: torch.Tensor, iterations: int) -> torch.Tensor:
    """The Newton steps written out component-wise (the pre-#13 unrolled form of nearest_rotation)."""
    def cross(a, b):
        ax, ay, az = a.unbind(-1)
        bx, by, bz = b.unbind(-1)
        return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], -1)
    for _ in range(iterations):
        a, b, c = x[..., 0, :], x[..., 1, :], x[..., 2, :]
        cof = torch.stack([cross(b, c), cross(c, a), cross(a, b)], -2)
        det = (a * cof[..., 0, :]).sum(-1)[..., None, None]
        det = torch.where(det.abs() < 1e-30, torch.full_like(det, 1e-30), det)
        inv_t = cof / det
        g = torch.sqrt(torch.sqrt((inv_t * inv_t).sum((-1, -2), keepdim=True) /
                                  torch.clamp((x * x).sum((-1, -2), keepdim=True), min=1e-30)))
        x = 0.5 * (g * x + inv_t / g)
    return x


def test_polar_loop_is_the_unrolled_iteration_bitwise():
    from cranio_export.face_fit.rotations import _polar_newton

    h = torch.randn(200, 3, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    h[:3] = h[:3, :1].transpose(1, 2) * h[:3, 1:2]  # rank 1: the tiny-determinant guard
    h[3] = 0.0
    assert np.array_equal(_polar_newton(h, 10).numpy(), _polar_reference(h, 10).numpy(), equal_nan=True)


def test_graph_is_lean(setup):
    """#13: the Newton polar steps export as ONNX Loop nodes and the cross products as Gathers, not
    2,000+ unrolled elementwise nodes (session-open time grows with the node count)."""
    _, _, _, exported = setup
    nodes = onnx.load_from_string(exported["learned"]).graph.node
    ops = [n.op_type for n in nodes if n.op_type != "Constant"]
    assert ops.count("Loop") == 2 and len(ops) < 360, (len(ops), ops.count("Loop"))
