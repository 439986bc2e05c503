"""MediaPipe's TFLite custom ops (mediapipe/util/tflite/operations/*.cc) as torch modules.

The attention face mesh (face_landmark_with_attention.tflite) crops its eye and lip regions out of
an intermediate feature map with three custom ops, all version 2 in the file:

- ``Landmarks2TransformMatrix`` (landmarks [N, P, 3] -> matrix [N, 4, 4]): rotation from two
  landmarks (atan2 of right - left, subtracted from target_rotation_radians), the box of a landmark
  subset in that rotated frame, then shift(centre) * rotate(-r) * scale(scale_xy * box / out_hw) *
  shift(-out_hw / 2): the matrix maps output-grid coordinates to input coordinates.
- ``TransformTensorBilinear`` (features [N, H, W, C], matrix -> [N, oh, ow, C]): every output
  pixel (x, y) reads the input at the first two matrix rows applied to (x, y, 0, 1) after the
  align-corners correction (t += 0.5 a_x + 0.5 a_y - 0.5); a sample outside [0, W-1] x [0, H-1] is 0,
  inside it is bilinear.
- ``TransformLandmarks`` (landmarks [N, K, d], matrix -> [N, K, d]): (x, y) through the first two
  matrix rows, z (when d = 3) copied.

Attributes come from the op's flexbuffer custom_options, so nothing here is specific to one file.
No atan2 (ONNX has none): cos/sin of the rotation come from the normalised landmark difference.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn


class Landmarks2TransformMatrixV2(nn.Module):
    def __init__(self, opts: dict):
        super().__init__()
        for k in ("left_rotation_idx", "right_rotation_idx", "output_height", "output_width",
                  "scale_x", "scale_y", "subset_idxs"):
            if k not in opts:
                raise ValueError(f"Landmarks2TransformMatrix: custom option {k!r} missing")
        self.left, self.right = int(opts["left_rotation_idx"]), int(opts["right_rotation_idx"])
        self.out_w, self.out_h = float(opts["output_width"]), float(opts["output_height"])
        self.scale_x, self.scale_y = float(opts["scale_x"]), float(opts["scale_y"])
        self.target = float(opts.get("target_rotation_radians", 0.0))
        # subset_idxs: a flat list read as index pairs (an odd last one paired with itself); the
        # box is over every listed landmark
        idx = np.asarray(opts["subset_idxs"], np.int64).reshape(-1)
        if idx.size == 0 or idx.min() < 0 or min(self.left, self.right) < 0 or \
                min(self.out_w, self.out_h, self.scale_x, self.scale_y) <= 0:
            raise ValueError("Landmarks2TransformMatrix: invalid custom options")
        self.register_buffer("subset", torch.from_numpy(idx), persistent=False)

    def forward(self, lm: torch.Tensor) -> torch.Tensor:
        d = lm[:, self.right, :2] - lm[:, self.left, :2]
        n = torch.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
        degenerate = (n <= 0).to(torch.float32)  # atan2(0, 0) = 0
        safe = n + degenerate
        ca, sa = d[:, 0] / safe + degenerate, d[:, 1] / safe  # cos, sin of atan2(dy, dx)
        ct, st = float(np.cos(self.target)), float(np.sin(self.target))
        c = ct * ca + st * sa  # r = target - atan2(dy, dx)
        s = st * ca - ct * sa
        p = lm.index_select(1, self.subset)
        x, y = p[..., 0], p[..., 1]
        c_, s_ = c[:, None], s[:, None]
        xr, yr = c_ * x - s_ * y, s_ * x + c_ * y
        x0, x1 = torch.amin(xr, dim=1), torch.amax(xr, dim=1)
        y0, y1 = torch.amin(yr, dim=1), torch.amax(yr, dim=1)
        mx, my = (x0 + x1) / 2, (y0 + y1) / 2
        cx, cy = c * mx + s * my, -s * mx + c * my  # rotated back by -r
        sx = self.scale_x * (x1 - x0) / self.out_w
        sy = self.scale_y * (y1 - y0) / self.out_h
        a00, a01, a10, a11 = c * sx, s * sy, -s * sx, c * sy  # rotate(-r) * scale
        hx, hy = -self.out_w / 2.0, -self.out_h / 2.0
        t0 = cx + (a00 * hx + a01 * hy)
        t1 = cy + (a10 * hx + a11 * hy)
        z, o = torch.zeros_like(c), torch.ones_like(c)
        rows = [torch.stack([a00, a01, z, t0], -1), torch.stack([a10, a11, z, t1], -1),
                torch.stack([z, z, o, z], -1), torch.stack([z, z, z, o], -1)]
        return torch.stack(rows, -2)


class TransformTensorBilinearV2(nn.Module):
    """NCHW features in and out (the graph runner keeps 4-D activations NCHW)."""

    def __init__(self, opts: dict, in_hw: tuple[int, int]):
        super().__init__()
        self.out_h, self.out_w = int(opts["output_height"]), int(opts["output_width"])
        self.in_h, self.in_w = int(in_hw[0]), int(in_hw[1])
        ys, xs = np.meshgrid(np.arange(self.out_h, dtype=np.float32), np.arange(self.out_w, dtype=np.float32),
                             indexing="ij")
        self.register_buffer("gx", torch.from_numpy(xs.reshape(1, -1)), persistent=False)
        self.register_buffer("gy", torch.from_numpy(ys.reshape(1, -1)), persistent=False)

    def forward(self, feat: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        h, w = self.in_h, self.in_w
        ax, ay = m[:, 0, :], m[:, 1, :]
        tx = ax[:, 3] + (ax[:, 0] * 0.5 + ax[:, 1] * 0.5 - 0.5)  # align-corners correction
        ty = ay[:, 3] + (ay[:, 0] * 0.5 + ay[:, 1] * 0.5 - 0.5)
        x = ax[:, 0:1] * self.gx + ax[:, 1:2] * self.gy + tx[:, None]  # [N, oh*ow]
        y = ay[:, 0:1] * self.gx + ay[:, 1:2] * self.gy + ty[:, None]
        inside = ((x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)).to(torch.float32)
        x0, y0 = torch.floor(x), torch.floor(y)
        fx, fy = x - x0, y - y0
        flat = feat.reshape(feat.shape[0], feat.shape[1], h * w)

        def tap(yi, xi):
            # a tap past the last row/column reads 0 in MediaPipe; clamped here it is weighted 0
            # (it is only reached with fraction 0, at exactly W-1 or H-1)
            xi = torch.clamp(xi, 0.0, w - 1.0).to(torch.int64)
            yi = torch.clamp(yi, 0.0, h - 1.0).to(torch.int64)
            idx = (yi * w + xi).unsqueeze(1).expand(-1, flat.shape[1], -1)
            return torch.gather(flat, 2, idx)

        q11, q21 = tap(y0, x0), tap(y0, x0 + 1)
        q12, q22 = tap(y0 + 1, x0), tap(y0 + 1, x0 + 1)
        fx_, fy_ = fx.unsqueeze(1), fy.unsqueeze(1)
        upper = (1.0 - fx_) * q11 + fx_ * q21
        lower = (1.0 - fx_) * q12 + fx_ * q22
        out = (fy_ * lower + (1.0 - fy_) * upper) * inside.unsqueeze(1)
        return out.reshape(feat.shape[0], feat.shape[1], self.out_h, self.out_w)


class TransformLandmarksV2(nn.Module):
    def __init__(self, dims: int):
        super().__init__()
        if dims not in (2, 3):
            raise ValueError(f"TransformLandmarks: {dims} dimensions per landmark (2 or 3)")
        self.dims = dims

    def forward(self, lm: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        x, y = lm[..., 0], lm[..., 1]
        a = m.unsqueeze(1)  # [N, 1, 4, 4]
        u = a[..., 0, 0] * x + a[..., 0, 1] * y + a[..., 0, 3]
        v = a[..., 1, 0] * x + a[..., 1, 1] * y + a[..., 1, 3]
        parts = [u, v] + ([lm[..., 2]] if self.dims == 3 else [])
        return torch.stack(parts, -1)


def make_step(graph, op, shapes: dict) -> nn.Module:
    """The torch module for one custom operator (name 'CUSTOM:<code>:v<version>')."""
    _, code, version = op.op.split(":")
    name = f"{code} {version}"
    if name == "Landmarks2TransformMatrix v2":
        if len(shapes[op.inputs[0]]) != 3:
            raise NotImplementedError(f"{graph.path.name}: {name} on a {shapes[op.inputs[0]]} input")
        return Landmarks2TransformMatrixV2(op.options)
    if name == "TransformTensorBilinear v2":
        _, h, w, _ = shapes[op.inputs[0]]
        o = shapes[op.outputs[0]]
        if (int(o[1]), int(o[2])) != (int(op.options["output_height"]), int(op.options["output_width"])):
            raise ValueError(f"{graph.path.name}: {name} output shape {o} disagrees with its options")
        return TransformTensorBilinearV2(op.options, (h, w))
    if name == "TransformLandmarks v2":
        # MediaPipe's v2 parser takes the landmark dimension from the output's last axis
        return TransformLandmarksV2(int(shapes[op.outputs[0]][-1]))
    raise NotImplementedError(f"{graph.path.name}: MediaPipe custom op {code} version {version[1:]} not supported")
