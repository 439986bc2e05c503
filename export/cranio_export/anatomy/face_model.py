"""FLAME-style linear face model on the MediaPipe 468-vertex topology (torch, exports to ONNX).

Math (docs/contract.md, binding):

    V0 = mean + sum_k shape_k * shape_basis_k + sum_e expression_e * expression_basis_e
    V  = lerp(V0_i, Rot(axis, jaw) (V0_i - hinge) + hinge, jaw_weights_i)        per vertex i

``Rot(axis, jaw)`` is the right-handed rotation by ``jaw`` radians about ``jaw_hinge[1]`` (+x), which
moves the chin (anterior, below the hinge) down and back for jaw > 0. Output is in mm in the head
frame; the global pose is a separate weak-perspective step (:meth:`FaceModel.pose`):
``p = scale * R(rotation) X + translation`` with ``rotation`` an axis-angle vector, head -> camera.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

# Below this angle (rad) the Rodrigues coefficients use their Taylor series (no 0/0).
_SMALL_ANGLE = 1e-4


def skew(v: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3] cross-product matrices."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(v.shape[:-1] + (3, 3))


def axis_angle_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """Rodrigues: axis-angle [..., 3] (rad) -> rotation matrices [..., 3, 3].

    R = I + a K + b K^2 with K = skew(r), a = sin t / t, b = (1 - cos t) / t^2, t = |r|; a and b
    switch to their series near t = 0 so the map is smooth and finite (also for gradients)."""
    t2 = (r * r).sum(-1, keepdim=True)
    small = t2 < _SMALL_ANGLE ** 2
    t2_safe = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(t2_safe)
    a = torch.where(small, 1.0 - t2 / 6.0, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2_safe)
    k = skew(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device).expand(k.shape)
    return eye + a[..., None] * k + b[..., None] * (k @ k)


class FaceModel(nn.Module):
    """Identity shape, expression and jaw -> 468 face vertices (mm, head frame)."""

    def __init__(self, mean, shape_basis, expression_basis, jaw_weights, jaw_hinge):
        super().__init__()
        f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
        mean, shape_basis, expression_basis = f32(mean), f32(shape_basis), f32(expression_basis)
        jaw_weights, jaw_hinge = f32(jaw_weights), f32(jaw_hinge)
        v = mean.shape[0]
        if mean.shape != (v, 3):
            raise ValueError(f"mean must be [V,3], got {tuple(mean.shape)}")
        if shape_basis.ndim != 3 or shape_basis.shape[1:] != (v, 3):
            raise ValueError(f"shape_basis must be [K,{v},3], got {tuple(shape_basis.shape)}")
        if expression_basis.ndim != 3 or expression_basis.shape[1:] != (v, 3):
            raise ValueError(f"expression_basis must be [E,{v},3], got {tuple(expression_basis.shape)}")
        if jaw_weights.shape != (v,):
            raise ValueError(f"jaw_weights must be [{v}], got {tuple(jaw_weights.shape)}")
        if jaw_hinge.shape != (2, 3):
            raise ValueError(f"jaw_hinge must be [2,3] (point, axis), got {tuple(jaw_hinge.shape)}")
        if abs(float(jaw_hinge[1].norm()) - 1.0) > 1e-4:
            raise ValueError("jaw_hinge[1] (hinge axis) must be a unit vector")
        for name, t in (("mean", mean), ("shape_basis", shape_basis),
                        ("expression_basis", expression_basis), ("jaw_weights", jaw_weights),
                        ("jaw_hinge", jaw_hinge)):
            if not torch.isfinite(t).all():
                raise ValueError(f"{name} contains NaN or inf")
        self.register_buffer("mean", mean)
        self.register_buffer("shape_basis", shape_basis)
        self.register_buffer("expression_basis", expression_basis)
        self.register_buffer("jaw_weights", jaw_weights)
        self.register_buffer("jaw_hinge", jaw_hinge)
        self._nv = int(v)                      # a Python int, so tracing keeps N dynamic

    @classmethod
    def from_npz(cls, path: str | Path) -> "FaceModel":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: face model file not found")
        with np.load(path, allow_pickle=False) as z:
            missing = {"mean", "shape_basis", "expression_basis", "jaw_weights", "jaw_hinge"} - set(z.files)
            if missing:
                raise ValueError(f"{path}: missing arrays {sorted(missing)}")
            return cls(z["mean"], z["shape_basis"], z["expression_basis"], z["jaw_weights"], z["jaw_hinge"])

    @property
    def num_shape(self) -> int:
        return int(self.shape_basis.shape[0])

    @property
    def num_expression(self) -> int:
        return int(self.expression_basis.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.mean.shape[0])

    def forward(self, shape: torch.Tensor, expression: torch.Tensor, jaw: torch.Tensor) -> torch.Tensor:
        # Computed in float64 and rounded once at the end: vertex values reach ~130 mm, where one
        # float32 ulp is 7.6e-6..1.5e-5, so float32 summation-order differences between torch and
        # ONNX Runtime would exceed the contract's 1e-5 parity bound.
        d = torch.float64
        v = self._nv
        v0 = (self.mean.to(d).reshape(1, v * 3)
              + shape.to(d) @ self.shape_basis.to(d).reshape(-1, v * 3)
              + expression.to(d) @ self.expression_basis.to(d).reshape(-1, v * 3)).reshape(-1, v, 3)
        hinge, axis = self.jaw_hinge[0].to(d), self.jaw_hinge[1].to(d)
        rot = axis_angle_to_matrix(jaw.to(d) * axis)                # [N,3,3]
        opened = (v0 - hinge) @ rot.transpose(1, 2) + hinge
        w = self.jaw_weights.to(d)[None, :, None]
        return (v0 + w * (opened - v0)).to(shape.dtype)

    @staticmethod
    def pose(vertices: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor,
             scale: torch.Tensor) -> torch.Tensor:
        """Weak perspective: p = scale * R(rotation) X + translation (image px / MediaPipe z)."""
        r = axis_angle_to_matrix(rotation)
        return scale[:, :, None] * torch.einsum("nij,nvj->nvi", r, vertices) + translation[:, None, :]


FACE_MODEL_LICENSE = "CC-BY-SA-2.1-JP (derived from BodyParts3D) and Apache-2.0 (MediaPipe canonical face mesh)"
FACE_MODEL_CREDIT = ("Face topology: MediaPipe canonical face model (Google, Apache-2.0) via py-feat 2.1.5. "
                     "Shape basis from the cranio synthetic reference population built from BodyParts3D, "
                     "(c) The Database Center for Life Science, licensed under CC Attribution-Share Alike 2.1 "
                     "Japan. Reference model, not clinical data.")


def export_face_decoder(model: FaceModel, path: str | Path, version: str = "0.1.0", opset: int = 17) -> Path:
    """Write face_decoder.onnx: (shape [N,K], expression [N,E], jaw [N,1]) -> vertices [N,468,3]."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    n = 2
    args = (torch.zeros(n, model.num_shape), torch.zeros(n, model.num_expression), torch.zeros(n, 1))
    torch.onnx.export(
        model, args, str(path), input_names=["shape", "expression", "jaw"], output_names=["vertices"],
        dynamic_axes={"shape": {0: "N"}, "expression": {0: "N"}, "jaw": {0: "N"}, "vertices": {0: "N"}},
        opset_version=opset, do_constant_folding=True, dynamo=False)
    m = onnx.load(str(path))
    meta = {
        "name": "face_decoder",
        "version": version,
        "description": "FLAME-style linear face model on the MediaPipe 468-vertex canonical topology: "
                       "mean + shape_basis*shape + expression_basis*expression, then jaw rotation about "
                       "the condylar hinge blended by per-vertex jaw weights.",
        "inputs": "shape float32 [N,K] (identity, ~N(0,1)); expression float32 [N,E]; jaw float32 [N,1] "
                  "(rad, positive = mouth open). Output vertices float32 [N,468,3] mm, head frame "
                  "(+x subject's left, +y superior, +z anterior, origin midpoint of porions), pose not applied.",
        "license": FACE_MODEL_LICENSE,
        "credit": FACE_MODEL_CREDIT,
        "num_shape": str(model.num_shape),
        "num_expression": str(model.num_expression),
        "num_vertices": str(model.num_vertices),
        "jaw_hinge": ",".join(f"{x:.6f}" for x in model.jaw_hinge.flatten().tolist()),
    }
    del m.metadata_props[:]
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    return path


def main(argv=None) -> int:
    """python -m cranio_export.anatomy.face_model --model build/anatomy/face_model.npz --out face_decoder.onnx"""
    import argparse

    import onnxruntime as ort

    ap = argparse.ArgumentParser(description="Export the face decoder to ONNX and check torch/ONNX parity")
    ap.add_argument("--model", default="build/anatomy/face_model.npz")
    ap.add_argument("--out", default="build/export/face_decoder.onnx")
    ap.add_argument("--version", default="0.1.0")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    fm = FaceModel.from_npz(a.model)
    path = export_face_decoder(fm, a.out, a.version)
    rng = np.random.default_rng(0)
    n = 16
    feeds = {"shape": rng.normal(size=(n, fm.num_shape)).astype(np.float32),
             "expression": rng.uniform(-0.5, 1.0, (n, fm.num_expression)).astype(np.float32),
             "jaw": rng.uniform(-0.1, 0.5, (n, 1)).astype(np.float32)}
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = 1, 1
    got = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"]).run(None, feeds)[0]
    ref = fm(*(torch.from_numpy(feeds[k]) for k in ("shape", "expression", "jaw"))).detach().numpy()
    diff = float(np.abs(got - ref).max())
    print(f"wrote {path} (K={fm.num_shape}, E={fm.num_expression}); torch vs ONNX max abs diff {diff:.3g} mm")
    if diff > 1e-5:
        raise SystemExit(f"parity failed: {diff} > 1e-5")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
