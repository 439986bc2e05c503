"""Rotation helpers written with elementwise torch ops, index Gathers and one scripted loop, so they
export to plain ONNX (standard opset, no contrib ops) with few nodes (#13: ONNX Runtime's session-open
time grows with the node count).

ONNX has no SVD, eigen-solver or matrix inverse, so the nearest rotation is found by a fixed number
of scaled Newton polar iterations with an explicit 3x3 cofactor inverse, and matrix -> axis-angle
goes through a branch-free Shepperd quaternion (stable at angle pi, which a frontal face has:
head -> camera is diag(1, -1, -1)).
"""
from __future__ import annotations

import torch

# One Rodrigues map for the whole export side: the face model's (contract math, exact near angle 0).
from ..anatomy.face_model import axis_angle_to_matrix, skew  # noqa: F401  (re-exported)


# Pair-product tables (#13: face_fit is per-node cost on tiny tensors, so every formula below is written
# to export to as few ONNX nodes as possible). _pair_diff(v, idx)[..., m] = v[i00] v[i01] - v[i10] v[i11]
# for idx[m] = ((i00, i01), (i10, i11)): one Gather, one ReduceProd and one MatMul with (1, -1) (exact:
# a product by +-1 and one rounding, the same bits as a Sub) instead of 6 Gathers, 2 Muls and a Sub.
_NEXT, _PREV = [1, 2, 0], [2, 0, 1]
# cross product of the two halves of a [..., 6] vector (a, b): a_n b_p - a_p b_n
_CROSS_IDX = [[[_NEXT[i], 3 + _PREV[i]], [_PREV[i], 3 + _NEXT[i]]] for i in range(3)]
# cofactor matrix of a row-major [..., 9] 3x3 (rows: cross products of rows (b, c), (c, a), (a, b))
_COF_IDX = [[[3 * _NEXT[i] + _NEXT[j], 3 * _PREV[i] + _PREV[j]], [3 * _NEXT[i] + _PREV[j], 3 * _PREV[i] + _NEXT[j]]]
            for i in range(3) for j in range(3)]


def _pair_diff(v: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return v[:, idx].prod(-1) @ torch.tensor([1.0, -1.0], dtype=v.dtype)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a x b along the last axis: (ay bz - az by, az bx - ax bz, ax by - ay bx)."""
    return a[..., _NEXT] * b[..., _PREV] - a[..., _PREV] * b[..., _NEXT]


# matrix_to_axis_angle's table: 4 q q^T (row-major 4x4, q = (w, x, y, z)) as an affine map of the
# row-major rotation: the diagonal is 1 + (+-m00 +- m11 +- m22), the off-diagonal entries the sums and
# differences m21 - m12, m02 - m20, m10 - m01, m01 + m10, m02 + m20, m12 + m21 (Shepperd's numerators).
def _qq_table() -> tuple[list[list[float]], list[float]]:
    w = [[0.0] * 16 for _ in range(9)]
    diag_signs = ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))
    for k, sg in enumerate(diag_signs):
        for c, d in enumerate((0, 4, 8)):
            w[d][5 * k] = float(sg[c])
    pairs = {(0, 1): (7, 5, -1), (0, 2): (2, 6, -1), (0, 3): (3, 1, -1),
             (1, 2): (1, 3, 1), (1, 3): (2, 6, 1), (2, 3): (5, 7, 1)}
    for (i, j), (a, b, sg) in pairs.items():
        for col in (4 * i + j, 4 * j + i):
            w[a][col] += 1.0
            w[b][col] += float(sg)
    return w, [1.0 if i % 5 == 0 else 0.0 for i in range(16)]


_QQ_W, _QQ_B = _qq_table()


def matrix_to_axis_angle(r: torch.Tensor) -> torch.Tensor:
    """[N, 3, 3] rotation -> axis-angle [N, 3] rad, angle in [0, pi].

    Shepperd's method without data-dependent control flow: 4 q q^T is an affine function of the matrix
    (one Gemm); its row with the largest diagonal (best conditioned; the first on ties) is 4 q_k q, a
    multiple of the quaternion. The axis-angle vector v * 2 atan(|v| / w) / |v| of (w, v) is invariant
    to that multiple and to its sign, so the row is used as it is (no normalisation, no sign flip).
    w = 0 (angle pi) gives atan(inf) = pi / 2; |v| = 0 gives 0.
    """
    m = r.reshape(-1, 9)
    qq = torch.addmm(torch.tensor(_QQ_B, dtype=r.dtype), m, torch.tensor(_QQ_W, dtype=r.dtype))   # [N, 16]
    k = torch.argmax(qq[:, [0, 5, 10, 15]], -1, keepdim=True)
    row = torch.gather(qq, 1, k * 4 + torch.arange(4))                 # 4 q_k (w, x, y, z)
    w, v = row.split([1, 3], 1)
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    angle = torch.atan(n / (w + 0.0))                                  # + 0: w = -0 reads as +0 (atan2's pi)
    return v * (2.0 * angle / torch.clamp(n, min=1e-30))


def _newton_step(x: torch.Tensor, cof_idx: torch.Tensor, sign: torch.Tensor, first_row: torch.Tensor,
                 tiny: torch.Tensor) -> torch.Tensor:
    """One scaled Newton step of nearest_rotation on row-major 3x3 matrices stored as the columns of
    x [9, N] (the batch last, so the cofactor Gather needs no Slice), up to a positive factor per matrix:
    with g = (|X^-T| / |X|)^(1/2), g X + X^-T / g = (|X^-T| |X|)^(1/2) (X / |X| + X^-T / |X^-T|), and
    X^-T / |X^-T| = sign(det X) C / |C| for the cofactor matrix C. The iteration is scale-invariant and
    the result's rows are normalised, so the factor changes nothing; the step needs no division by the
    determinant (13 ONNX nodes). A singular X (det 0: sign 0) or one with C = 0 (rank 1) stays where it
    is, normalised."""
    cof = sign @ x[cof_idx].prod(-2)                          # cofactor matrix C, [9, N]
    det = first_row @ (x * cof)                               # [1, N], expansion along the first row
    cof = cof / torch.max(torch.linalg.vector_norm(cof, dim=0, keepdim=True), tiny)
    return x / torch.linalg.vector_norm(x, dim=0, keepdim=True) + torch.sign(det) * cof


@torch.jit.script
def _polar_newton(x: torch.Tensor, iterations: int, cof_idx: torch.Tensor, sign: torch.Tensor,
                  first_row: torch.Tensor, tiny: torch.Tensor) -> torch.Tensor:
    """Scripted so that the ONNX export writes one Loop node around _newton_step (issue #13: session-open
    time grows with the node count)."""
    for _ in range(iterations):
        x = _newton_step(x, cof_idx, sign, first_row, tiny)
    return x


def _polar_consts(dtype: torch.dtype) -> tuple[torch.Tensor, ...]:
    """_newton_step's constants: cofactor table, (1, -1), first-row selector, cofactor norm floor."""
    return (torch.tensor(_COF_IDX), torch.tensor([1.0, -1.0], dtype=dtype),
            torch.tensor([1.0] * 3 + [0.0] * 6, dtype=dtype), torch.tensor(1e-300, dtype=dtype))


def nearest_rotation(h: torch.Tensor, iterations: int = 10, loop: bool = True) -> torch.Tensor:
    """Orthogonal polar factor of [N, 3, 3] (the Procrustes rotation maximising tr(R^T h)).

    Scaled Newton iteration X <- (g X + X^{-T} / g) / 2 with Frobenius scaling g = (|X^-1| / |X|)^(1/2)
    (Higham), which converges quadratically from any nonsingular start (computed up to a factor per
    step, _newton_step): on random matrices, 5 steps give the 10-step result to 3.3e-16 up to condition
    number 11 and within 3.1e-10 at any condition number, 6 steps to 4.4e-16
    (tests/test_face_fit_export.py). If h has negative determinant (a reflection would fit better, which
    a face never does unless the data are degenerate), the third row is replaced by the cross product of
    the first two so the result is always a proper rotation that keeps the image-plane rows. loop=False
    unrolls the steps in an ONNX export (more nodes, no Loop).
    """
    x = h.permute(1, 2, 0).reshape(9, -1)                     # row-major matrices as columns
    consts = _polar_consts(x.dtype)
    if loop:
        x = _polar_newton(x, iterations, *consts)
    else:
        for _ in range(iterations):
            x = _newton_step(x, *consts)
    a, b, _ = x.T.split(3, 1)
    return _rows_to_rotation(a, b)


def _rows_to_rotation(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Gram-Schmidt of two rows [N, 3] -> rows-orthonormal [N, 3, 3], the third row their cross product."""
    r0 = a / torch.clamp(torch.linalg.vector_norm(a, dim=-1, keepdim=True), min=1e-6)
    b = b - (r0 * b).sum(-1, keepdim=True) * r0
    r01 = torch.cat([r0, b / torch.clamp(torch.linalg.vector_norm(b, dim=-1, keepdim=True), min=1e-6)], -1)
    return torch.cat([r01, _pair_diff(r01, torch.tensor(_CROSS_IDX))], -1).reshape(-1, 3, 3)


def six_d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """Zhou et al.'s continuous 6D rotation representation [N, 6] -> rows-orthonormal [N, 3, 3]."""
    return _rows_to_rotation(*x.split(3, 1))


def rotation_angle_deg(r_a: torch.Tensor, r_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations [..., 3, 3], degrees."""
    rel = r_a @ r_b.transpose(-1, -2)
    return torch.rad2deg(torch.linalg.norm(matrix_to_axis_angle(rel), dim=-1))


def euler_camera(yaw: torch.Tensor, pitch: torch.Tensor, roll: torch.Tensor) -> torch.Tensor:
    """Head -> camera rotation for a head turned by yaw (about the camera's vertical axis),
    pitch (about its horizontal axis) and roll (about the optical axis), applied to the frontal pose
    diag(1, -1, -1). Radians; yaw > 0 turns the face toward the image's right."""
    def rot(axis: int, ang: torch.Tensor) -> torch.Tensor:
        v = torch.zeros(ang.shape + (3,), dtype=ang.dtype)
        v[..., axis] = ang
        return axis_angle_to_matrix(v)
    frontal = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=yaw.dtype))
    return rot(2, roll) @ rot(0, pitch) @ rot(1, -yaw) @ frontal


__all__ = ["skew", "axis_angle_to_matrix", "matrix_to_axis_angle",
           "nearest_rotation", "six_d_to_matrix", "rotation_angle_deg", "euler_camera"]
