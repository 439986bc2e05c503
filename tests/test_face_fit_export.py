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


def _random_h(n, cond, seed):
    g = torch.Generator().manual_seed(seed)
    q1, q2 = (torch.linalg.qr(torch.randn(n, 3, 3, generator=g, dtype=torch.float64))[0] for _ in range(2))
    s = torch.exp(torch.rand(n, 3, generator=g, dtype=torch.float64) * np.log(cond))
    s[:, 0], s[:, 1] = 1.0, cond
    return q1 @ torch.diag_embed(s) @ q2


def test_polar_steps_are_the_componentwise_iteration():
    """The lean Newton step (cofactors by one Gather, [9, N] layout, scripted Loop, no division by the
    determinant) is the component-wise iteration up to a positive factor, to rounding; singular inputs stay
    finite; the Loop and the unrolled steps agree bitwise."""
    from cranio_export.face_fit.rotations import _newton_step, _polar_consts, _polar_newton, nearest_rotation

    h = torch.randn(200, 3, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    h[:3] = h[:3, :1].transpose(1, 2) * h[:3, 1:2]  # rank 1: cofactors 0
    x0 = h / torch.sqrt((h * h).sum((1, 2), keepdim=True))
    consts = _polar_consts(torch.float64)
    cols = x0.permute(1, 2, 0).reshape(9, -1)
    looped = _polar_newton(cols, 10, *consts)
    unrolled = cols
    for _ in range(10):
        unrolled = _newton_step(unrolled, *consts)
    assert torch.equal(looped, unrolled)
    got = looped.T.reshape(-1, 3, 3)
    ref = _polar_reference(x0, 10)
    assert torch.isfinite(got).all()                    # rank 1 too
    got, ref = got[3:], ref[3:]                         # the lean step is Newton's up to a factor per step
    norm = lambda m: m / torch.sqrt((m * m).sum((1, 2), keepdim=True))  # noqa: E731
    assert (norm(got) - norm(ref)).abs().max() < 1e-13, (norm(got) - norm(ref)).abs().max()
    assert torch.equal(nearest_rotation(h, 6, loop=True), nearest_rotation(h, 6, loop=False))


@pytest.mark.parametrize("cond", [1.0, 11.0, 1e3, 1e6, 1e12])
def test_five_polar_steps_reach_the_ten_step_rotation(cond):
    """The face fit's alignments run 5 Newton steps (RegressorConfig.polar_steps): the faces' cross-covariances
    have condition numbers <= 11 (2,000 held-out synthetic sets), where that is the 10-step rotation to
    rounding; at any condition number within 1e-9 (6 steps: to rounding). A reflection still comes out a
    proper rotation. 4 steps would not do (1.7e-8 at condition 11)."""
    from cranio_export.face_fit.regressor import RegressorConfig
    from cranio_export.face_fit.rotations import nearest_rotation

    steps = RegressorConfig(1, 1).polar_steps
    h = _random_h(500, cond, seed=int(np.log10(cond)) + 1)
    h[:50, 2] *= -1.0                                   # det < 0: the third row is the cross product
    r, r10 = nearest_rotation(h, steps), nearest_rotation(h, 10)
    assert (r - r10).abs().max() < (2e-15 if cond <= 11 else 1e-9), (r - r10).abs().max()
    assert (nearest_rotation(h, 6) - r10).abs().max() < 2e-15
    assert torch.allclose(torch.det(r), torch.ones(500, dtype=torch.float64), atol=1e-12)
    if cond == 11.0:
        assert (nearest_rotation(h, steps - 1) - r10).abs().max() > 1e-10  # the margin is real


def test_folded_first_layer_is_the_trained_layer(setup):
    """The export's first layer (0.2 and the ridge projection folded into the dev columns, mask interleaved)
    is the trained layer on the trained feature layout [0.2 dev, mask, R0, projection^T dev]."""
    arrays, batch, fitters, _ = setup
    reg = fitters["learned"]
    with torch.no_grad():
        dev, mask, _, rot0, _ = reg.align(batch["landmarks"])
        n = dev.shape[0]
        flat = dev.float().reshape(n, -1)
        trained = reg.body[0](torch.cat([flat * 0.2, mask.float().reshape(n, -1), rot0.float().reshape(n, 9),
                                         flat @ reg.projection], 1))
        feats = torch.cat([torch.cat([dev, mask], -1).reshape(n, -1), rot0.reshape(n, 9)], 1).float()
        lean = torch.nn.functional.linear(feats, reg.first_layer_weight(), reg.body[0].bias)
    assert (lean - trained).abs().max() <= 1e-5 * max(1.0, float(trained.abs().max()))


def test_graph_is_lean(setup):
    """#13: the Newton polar steps export as ONNX Loop nodes with a 13-op body, the alignment's sums as
    MatMuls and the rest without shape arithmetic: face_fit is ONNX Runtime's per-node cost."""
    _, _, _, exported = setup
    model = onnx.load_from_string(exported["learned"])
    ops = [n.op_type for n in model.graph.node if n.op_type != "Constant"]
    assert ops.count("Loop") == 2 and len(ops) < 180, (len(ops), ops.count("Loop"))  # 312 before #13 session 12
    assert not {"Shape", "ConstantOfShape", "Expand"} & set(ops), ops
    for loop in (n for n in model.graph.node if n.op_type == "Loop"):
        body = [n.op_type for n in loop.attribute[0].g.node if n.op_type not in ("Constant", "Identity")]
        assert len(body) <= 13, body


def test_output_dims_are_named(setup):
    """Output dims: N, then the fixed sizes (the exporter named them after ops, e.g. Mulrotation_dim_1)."""
    _, _, _, exported = setup
    for method in exported:
        dims = {o.name: [d.dim_param or d.dim_value for d in o.type.tensor_type.shape.dim]
                for o in onnx.load_from_string(exported[method]).graph.output}
        assert dims == {"shape": ["N", 10], "expression": ["N", 4], "jaw": ["N", 1], "rotation": ["N", 3],
                        "translation": ["N", 3], "scale": ["N", 1]}, (method, dims)
