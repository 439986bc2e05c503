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


# matrix_to_quaternion's tables (row-major flat indices of the 3x3 matrix). Candidate k's quaternion:
# component k = s_k / 2, the others = (m[a] + sign m[b]) / (2 s_k) for one of six numerators.
_DIAG = [0, 4, 8]
_SIGNS = ((1.0, -1.0, -1.0), (-1.0, 1.0, -1.0), (-1.0, -1.0, 1.0))  # 4 q_k^2 - 1 for x, y, z
_NUM_A, _NUM_B = [7, 2, 3, 1, 2, 5], [5, 6, 1, 3, 6, 7]              # m21-m12, m02-m20, m10-m01,
_NUM_SIGN = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)                          # m01+m10, m02+m20, m12+m21
_LAYOUT = [6, 0, 1, 2, 0, 6, 3, 4, 1, 3, 6, 5, 2, 4, 5, 6]            # [candidate w,x,y,z][component]; 6: diagonal
_IS_DIAG = [i % 5 == 0 for i in range(16)]
_ROW_OF = [i // 4 for i in range(16)]


def matrix_to_quaternion(r: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation -> unit quaternion [..., 4] (w, x, y, z), w >= 0.

    Shepperd's method: all four candidate formulas are evaluated and the best-conditioned one
    (largest denominator; the first on ties) is picked by index, so there is no data-dependent control
    flow. Written with table Gathers (#13: the component-wise form traced to ~140 ONNX nodes); the
    same additions, products and divisions in the same order, so the results are bitwise the same.
    """
    m = r.flatten(-2)
    diag = m[..., _DIAG]                                           # m00, m11, m22
    m00, m11, m22 = diag[..., 0:1], diag[..., 1:2], diag[..., 2:3]
    tr = m00 + m11 + m22
    signs = torch.tensor(_SIGNS, dtype=r.dtype)
    # 4*q_k^2 for each candidate k; the largest is >= 1, so sqrt is safe there.
    s = torch.sqrt(torch.clamp(torch.cat([1 + tr, 1 + signs[:, 0] * m00 + signs[:, 1] * m11 + signs[:, 2] * m22], -1),
                               min=1e-12))                          # [..., 4]
    num = m[..., _NUM_A] + torch.tensor(_NUM_SIGN, dtype=r.dtype) * m[..., _NUM_B]
    num = torch.cat([num, torch.zeros_like(tr)], -1)[..., _LAYOUT]   # [..., 16]
    s16 = s[..., _ROW_OF]
    q_all = torch.where(torch.tensor(_IS_DIAG), 0.5 * s16, num / (2 * s16))
    k = torch.argmax(torch.cat([tr, diag], -1), -1, keepdim=True)   # largest of (tr, m00, m11, m22)
    q = torch.gather(q_all, -1, k * 4 + torch.arange(4))
    q = q * torch.where(q[..., 0:1] < 0, -torch.ones_like(q[..., 0:1]), torch.ones_like(q[..., 0:1]))
    return q / torch.sqrt((q * q).sum(-1, keepdim=True))


def matrix_to_axis_angle(r: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation -> axis-angle [..., 3] rad, angle in [0, pi]."""
    q = matrix_to_quaternion(r)
    w, v = q[..., :1], q[..., 1:]
    n = torch.sqrt((v * v).sum(-1, keepdim=True))
    small = n < 1e-7
    angle = 2.0 * torch.atan2(n, w)
    factor = torch.where(small, 2.0 / torch.clamp(w, min=1e-12), angle / torch.where(small, torch.ones_like(n), n))
    return v * factor


# Index permutations for the gather-based cross product / cofactor: one Gather per operand instead
# of unbind + stack, which traced to ~21 ONNX nodes per cross product (issue #13: face_fit's graph
# was 2,812 nodes, most of them these). Same products and subtractions in the same order, so the
# results are bitwise those of the component-wise formulas.
_NEXT, _PREV = [1, 2, 0], [2, 0, 1]


def _cofactor(m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cofactor matrix (rows: cross products of the rows) and determinant [..., 1, 1] of [..., 3, 3]."""
    cof = _cross(m[..., _NEXT, :], m[..., _PREV, :])       # rows (b x c, c x a, a x b)
    det = (m[..., 0:1, :] * cof[..., 0:1, :]).sum(-1, keepdim=True)
    return cof, det


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a x b along the last axis: (ay bz - az by, az bx - ax bz, ax by - ay bx)."""
    return a[..., _NEXT] * b[..., _PREV] - a[..., _PREV] * b[..., _NEXT]


@torch.jit.script
def _polar_newton(x: torch.Tensor, iterations: int) -> torch.Tensor:
    """The scaled Newton steps of nearest_rotation. Scripted so that the ONNX export writes one Loop
    node with a ~25-node body instead of `iterations` unrolled copies (issue #13: session-open time
    grows with the node count). Same arithmetic as _cofactor / _cross, step for step."""
    nxt = torch.tensor([1, 2, 0])
    prv = torch.tensor([2, 0, 1])
    for _ in range(iterations):
        a = x.index_select(-2, nxt)                           # rows (b, c, a)
        b = x.index_select(-2, prv)                           # rows (c, a, b)
        cof = a.index_select(-1, nxt) * b.index_select(-1, prv) - a.index_select(-1, prv) * b.index_select(-1, nxt)
        det = (x[..., 0:1, :] * cof[..., 0:1, :]).sum(-1, keepdim=True)
        det = torch.where(det.abs() < 1e-30, torch.full_like(det, 1e-30), det)
        inv_t = cof / det                                     # X^{-T}
        g = torch.sqrt(torch.sqrt((inv_t * inv_t).sum((-1, -2), keepdim=True) /
                                  torch.clamp((x * x).sum((-1, -2), keepdim=True), min=1e-30)))
        x = 0.5 * (g * x + inv_t / g)
    return x


def nearest_rotation(h: torch.Tensor, iterations: int = 10) -> torch.Tensor:
    """Orthogonal polar factor of [..., 3, 3] (the Procrustes rotation maximising tr(R^T h)).

    Scaled Newton iteration X <- (g X + X^{-T} / g) / 2 with Frobenius scaling (Higham), which
    converges quadratically from any nonsingular start; 10 steps reach float32 precision for
    condition numbers up to ~1e6. If h has negative determinant (a reflection would fit better,
    which a face never does unless the data are degenerate), the third row is replaced by the cross
    product of the first two so the result is always a proper rotation that keeps the image-plane
    rows.
    """
    fro = torch.sqrt((h * h).sum((-1, -2), keepdim=True))
    x = _polar_newton(h / torch.clamp(fro, min=1e-30), iterations)
    r0, r1 = x[..., 0, :], x[..., 1, :]
    r0 = r0 / torch.sqrt((r0 * r0).sum(-1, keepdim=True))
    r1 = r1 - (r0 * r1).sum(-1, keepdim=True) * r0
    r1 = r1 / torch.sqrt((r1 * r1).sum(-1, keepdim=True))
    return torch.stack([r0, r1, _cross(r0, r1)], -2)


def six_d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """Zhou et al.'s continuous 6D rotation representation [..., 6] -> rows-orthonormal [..., 3, 3]."""
    a, b = x[..., :3], x[..., 3:]
    r0 = a / torch.sqrt(torch.clamp((a * a).sum(-1, keepdim=True), min=1e-12))
    b = b - (r0 * b).sum(-1, keepdim=True) * r0
    r1 = b / torch.sqrt(torch.clamp((b * b).sum(-1, keepdim=True), min=1e-12))
    return torch.stack([r0, r1, _cross(r0, r1)], -2)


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


__all__ = ["skew", "axis_angle_to_matrix", "matrix_to_quaternion", "matrix_to_axis_angle",
           "nearest_rotation", "six_d_to_matrix", "rotation_angle_deg", "euler_camera"]
