"""Skull decoder: 50 PCA coefficients (+ jaw opening) -> skull vertices in mm, head frame.

``V0 = mean + Σ_k coeff_k · sd_k · component_k`` (coefficients are in units of each component's
SD, docs/contract.md), then every mandible and lower-teeth vertex is moved to
``Rot(axis, jaw) · (V0 − hinge) + hinge`` (Rodrigues rotation about the condylar hinge, the same
hinge and sign as the face decoder: positive jaw opens the mouth, chin moving down); the cranium and
the upper teeth stay put. With skin-clearance tables (clearance.py) the decoder also takes the face
identity ``shape`` and finally keeps the bone inside that face (jaw-posed the same way).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .clearance import SkinClearance

PART_NAMES = ("cranium", "mandible", "upper_teeth", "lower_teeth")
MOVING_PARTS = (1, 3)  # mandible, lower teeth follow the jaw


def jaw_weights_from_parts(parts: np.ndarray) -> np.ndarray:
    parts = np.asarray(parts)
    return np.isin(parts, MOVING_PARTS).astype(np.float32)


def check_pca(mean, components, sd, parts, hinge) -> None:
    mean = np.asarray(mean)
    components = np.asarray(components)
    if mean.ndim != 2 or mean.shape[1] != 3:
        raise ValueError(f"skull decoder: mean must be [V,3], got {mean.shape}")
    v = mean.shape[0]
    if components.ndim != 3 or components.shape[1:] != (v, 3):
        raise ValueError(f"skull decoder: components must be [C,{v},3], got {components.shape}")
    if np.asarray(sd).shape != (components.shape[0],):
        raise ValueError(f"skull decoder: sd must be [{components.shape[0]}], got {np.asarray(sd).shape}")
    if np.asarray(parts).shape != (v,):
        raise ValueError(f"skull decoder: parts must be [{v}], got {np.asarray(parts).shape}")
    hinge = np.asarray(hinge)
    if hinge.shape != (2, 3) or abs(np.linalg.norm(hinge[1]) - 1.0) > 1e-4:
        raise ValueError(f"skull decoder: jaw_hinge must be [2,3] (point, unit axis), got {hinge!r}")
    for name, a in (("mean", mean), ("components", components), ("sd", sd), ("jaw_hinge", hinge)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"skull decoder: {name} contains NaN or inf")


class SkullDecoder(nn.Module):
    """``basis`` [C,V,3] is the SD-scaled PCA basis (component_k · sd_k), kept in its given dtype.

    The default bundle stores it as float16 (half the bytes; the rounding moves vertices by ~0.01 mm,
    measured in docs/bundle.md) and the graph casts it up, so torch and ONNX use the very same
    numbers and parity is unaffected.

    ``precision``: "float32" (default) computes the linear parts ``mean + coeffs @ basis`` over all
    vertices and the face's ``face_mean + shape @ face_basis`` in float32 and only the jaw rows and
    the skin clearance (a few thousand rows) in float64; "float64" computes everything in float64
    (the reference: the float32 decoder agrees with it to 2.3e-5 mm on the committed checkpoint:
    benchmarks/skull_decoder_precision.py).
    """

    def __init__(self, mean, basis, parts, hinge, clearance: dict | None = None, precision: str = "float32"):
        super().__init__()
        if precision not in ("float32", "float64"):
            raise ValueError(f"skull decoder: precision must be 'float32' or 'float64', got {precision!r}")
        self.precision = precision
        basis = np.asarray(basis)
        check_pca(mean, basis, np.ones(basis.shape[0]), parts, hinge)
        if basis.dtype not in (np.float16, np.float32):
            raise ValueError(f"skull decoder: basis dtype must be float16 or float32, got {basis.dtype}")
        mean = np.asarray(mean, np.float32)
        v = mean.shape[0]
        self.num_vertices = v
        self.num_coeffs = basis.shape[0]
        self.parts = np.asarray(parts, np.uint8).copy()  # not a buffer: the graph only needs the jaw rows
        self.register_buffer("mean", torch.from_numpy(mean.reshape(1, v * 3).copy()))
        self.register_buffer("basis", torch.from_numpy(np.ascontiguousarray(basis.reshape(self.num_coeffs, v * 3))))
        hinge = np.asarray(hinge, np.float32)
        self.register_buffer("hinge_point", torch.from_numpy(hinge[0].copy()))
        self.register_buffer("hinge_axis", torch.from_numpy(hinge[1].copy()))
        # Rodrigues matrices of the fixed axis, precomputed: R(θ) = I + sinθ K + (1 − cosθ) K².
        a = hinge[1].astype(np.float64)
        k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        self.register_buffer("rod_k", torch.from_numpy(k.astype(np.float32)))
        self.register_buffer("rod_k2", torch.from_numpy((k @ k).astype(np.float32)))
        # The jaw moves only the mandible and lower teeth: those rows are rotated and scattered back
        # by a gather through jaw_slot (0 = not moving, i + 1 = jaw_ids[i]) instead of blending all V.
        jaw_ids = np.flatnonzero(jaw_weights_from_parts(parts))
        jaw_slot = np.zeros(v, np.int32)
        jaw_slot[jaw_ids] = np.arange(1, len(jaw_ids) + 1)
        self.register_buffer("jaw_ids", torch.from_numpy(jaw_ids.astype(np.int32)))
        self.register_buffer("jaw_slot", torch.from_numpy(jaw_slot))
        self.clearance_tables = clearance
        self.clearance = None
        if clearance is not None:
            fmean = np.asarray(clearance["face_mean"], np.float32)
            fb = np.asarray(clearance["face_shape_basis"], np.float32)
            if fb.ndim != 3 or fb.shape[1:] != fmean.shape:
                raise ValueError(f"skull decoder: face_shape_basis {fb.shape} does not match face_mean {fmean.shape}")
            self.num_shape = fb.shape[0]
            self.num_face_vertices = fmean.shape[0]
            self.register_buffer("face_mean", torch.from_numpy(fmean.reshape(1, -1).copy()))
            # float16 like the skull basis (bundle size); ~0.005 mm against the 1 mm clearance.
            self.register_buffer("face_basis", torch.from_numpy(fb.reshape(fb.shape[0], -1).astype(np.float16)))
            self.register_buffer("face_jaw_weight", torch.from_numpy(
                np.asarray(clearance["face_jaw_weights"], np.float32).reshape(1, -1, 1).copy()))
            self.clearance = SkinClearance(clearance, mean)
            # The jaw rotation as R^T - I = sin(t) (-K) + cos(t) (-K^2) + K^2 (K^2 symmetric), from one
            # Sin of (t, t + pi/2), so that a jaw delta is one product (x - hinge) @ (R^T - I).
            k64 = k.astype(np.float64)
            self.register_buffer("sc_phase", torch.tensor([0.0, np.pi / 2], dtype=torch.float64))
            self.register_buffer("rot_coef", torch.from_numpy(np.stack([-k64.reshape(9), -(k64 @ k64).reshape(9)])))
            self.register_buffer("rot_bias", torch.from_numpy((k64 @ k64).reshape(9).copy()))
            # Both moves act on the union of the jaw and risk rows: union_jaw_w 1 on its jaw rows,
            # union_risk_pos the risk rows' places in it, union_risk_slot its rows in [0 | pushes].
            risk = np.asarray(clearance["clear_risk_ids"], np.int64)
            risk_slot = np.zeros(v, np.int32)
            risk_slot[risk] = np.arange(1, len(risk) + 1)
            union = np.union1d(jaw_ids, risk)
            self.register_buffer("union_jaw_w", torch.from_numpy(np.isin(union, jaw_ids).astype(np.uint8)[:, None]))
            for name, a in (("union_ids", union), ("union_risk_pos", np.searchsorted(union, risk)),
                            ("union_risk_slot", risk_slot[union])):
                self.register_buffer(name, torch.from_numpy(np.asarray(a, np.int32)))

    @classmethod
    def from_pca(cls, mean, components, sd, parts, hinge, basis_dtype=np.float16,
                 clearance: dict | None = None, precision: str = "float32") -> "SkullDecoder":
        check_pca(mean, components, sd, parts, hinge)
        basis = np.asarray(components, np.float64) * np.asarray(sd, np.float64)[:, None, None]
        return cls(mean, basis.astype(basis_dtype), parts, hinge, clearance=clearance, precision=precision)

    def basis_numpy(self) -> np.ndarray:
        return self.basis.numpy().reshape(self.num_coeffs, self.num_vertices, 3)

    def forward(self, skull_coeffs: torch.Tensor, jaw: torch.Tensor, shape: torch.Tensor | None = None) -> torch.Tensor:
        # The jaw rotation and the skin clearance run in float64 (their thresholds and nearest-triangle
        # choices should not flip on float32 rounding); the linear part over all V vertices -- a
        # [N,50] x [50,3V] product, 48 % of the decoder's time in float64 -- runs in `lin` (float32:
        # ~1e-5 mm at 130 mm, well under the float16 basis' own ~0.01 mm). The basis stays
        # float16/float32 in the file (Cast in the graph, folded by ONNX Runtime at load).
        d = torch.float64
        lin = torch.float32 if self.precision == "float32" else d
        v0 = (self.mean.to(lin) + skull_coeffs.to(lin) @ self.basis.to(lin)).reshape(-1, self.num_vertices, 3)
        out_dtype = skull_coeffs.dtype
        hinge = self.hinge_point.to(d)
        if self.clearance is None:
            moving = v0[:, self.jaw_ids.long()].to(d)  # [N,J,3]
            t = jaw.to(d).unsqueeze(-1)  # [N,1,1]
            rot = torch.eye(3, dtype=d) + torch.sin(t) * self.rod_k.to(d) + (1.0 - torch.cos(t)) * self.rod_k2.to(d)
            jaw_delta = _zero_row_first((moving - hinge) @ rot.transpose(1, 2) + hinge - moving)
            return (v0 + jaw_delta.to(lin)[:, self.jaw_slot.long()]).to(out_dtype)
        # ONNX Runtime's broadcasts along a short innermost axis ([N,M,3] - [3], [N,M,1] * [N,M,3]) cost
        # ~15 ns per row, 5-10x a same-shape op, so constants are expanded to the tensors' own shapes
        # (Expand of constants: folded at load) and per-row scalars stay scalars as long as they can.
        q = (torch.sin(jaw.to(d) + self.sc_phase) @ self.rot_coef + self.rot_bias).reshape(-1, 3, 3)  # R^T - I
        # Everything that moves is in the union of the jaw and risk rows: one gather of them, the jaw
        # delta on all of them (times 0 off the jaw, exact), the risk rows read from there.
        u = self.union_ids.shape[0]
        vu = v0[:, self.union_ids.long()]  # [N,U,3]
        xu = vu.to(d)
        delta = self.union_jaw_w.to(d).expand(u, 3) * ((xu - hinge.expand(u, 3)) @ q)
        p = (xu + delta)[:, self.union_risk_pos.long()]  # [N,R,3] jaw-posed risk rows
        # The face's identity part in `lin` as the skull's (a double GEMV is slow in ONNX Runtime; float32:
        # ~1e-5 mm on a face 100 mm across), posed in float64.
        f0 = (self.face_mean.to(lin) + shape.to(lin) @ self.face_basis.to(lin)).reshape(-1, self.num_face_vertices, 3).to(d)
        fshape = (self.num_face_vertices, 3)
        face = f0 + self.face_jaw_weight.to(d).reshape(fshape[:1] + (1,)).expand(fshape) * ((f0 - hinge.expand(fshape)) @ q)
        # ONNX Runtime cannot broadcast the clearance's tables against an empty batch, so it runs on
        # max(N, 1) rows (the mean pair fills in for N = 0).
        risk = self.clearance.clear_risk_ids.long()
        n_t = torch._shape_as_tensor(v0)[0]
        rows = torch.arange(torch.clamp(n_t, min=1))
        face_mean = self.face_mean.to(d).reshape(1, self.num_face_vertices, 3)
        rest_risk = self.mean.to(d).reshape(self.num_vertices, 3)[risk].unsqueeze(0)
        push = self.clearance(torch.cat([p, rest_risk], 0).index_select(0, rows),
                              torch.cat([face, face_mean], 0).index_select(0, rows))
        push = _zero_row_first(push.index_select(0, torch.arange(n_t)))
        moved = delta - push[:, self.union_risk_slot.long()]
        # Only the union rows change: written into v0 by one ScatterND on the flattened rows (a gather
        # of all V rows through a slot table cost ONNX Runtime 3x as much).
        rows_u = (torch.arange(n_t).unsqueeze(1) * self.num_vertices + self.union_ids.long()).reshape(-1)
        new_u = (vu + moved.to(lin)).reshape(-1, 3)
        out = v0.reshape(-1, 3).index_put((rows_u,), new_u).reshape(-1, self.num_vertices, 3)
        return out if out.dtype == out_dtype else out.to(out_dtype)  # no Cast node for float32 -> float32


def _zero_row_first(x: torch.Tensor) -> torch.Tensor:
    """[N,M,3] -> [N,M+1,3] with a zero row 0: what the vertices a slot table maps to 0 read."""
    return torch.cat([x[:, :1] * 0.0, x], 1)


def decode_numpy(mean, components, sd, parts, hinge, coeffs, jaw=None) -> np.ndarray:
    """float64 reference of SkullDecoder.forward for evaluation and tests."""
    coeffs = np.atleast_2d(np.asarray(coeffs, np.float64))
    comps = np.asarray(components, np.float64)
    v0 = np.asarray(mean, np.float64)[None] + np.einsum("nc,cvk->nvk", coeffs * np.asarray(sd, np.float64), comps)
    if jaw is None:
        return v0
    jaw = np.asarray(jaw, np.float64).reshape(-1)
    h = np.asarray(hinge, np.float64)
    a = h[1] / np.linalg.norm(h[1])
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    out = v0.copy()
    w = jaw_weights_from_parts(parts).astype(bool)
    for i, t in enumerate(jaw):
        r = np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * (k @ k)
        out[i, w] = (v0[i, w] - h[0]) @ r.T + h[0]
    return out


def project_numpy(mean, components, sd, vertices) -> np.ndarray:
    """Closed-form PCA projection of skull meshes [S,V,3] -> coefficients [S,C] in SD units."""
    x = np.asarray(vertices, np.float64) - np.asarray(mean, np.float64)[None]
    comps = np.asarray(components, np.float64)
    return np.einsum("svk,cvk->sc", x, comps) / np.asarray(sd, np.float64)[None]
