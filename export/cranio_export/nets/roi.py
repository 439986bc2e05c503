"""Image geometry shared by the detector and landmarker graphs (torch, ONNX-exportable).

Convention (docs/contract.md): image pixels with the origin at the top-left *corner* of the
top-left pixel, pixel centres at half-integers. An affine `A` [2,3] maps image px to crop px in
that convention. Crops are sampled as MediaPipe's ImageToTensor does (cv::warpAffine on pixel
indices): crop pixel (u, v) evaluates the image at A^-1(u, v) + 0.5, bilinearly, through
`grid_sample(..., align_corners=False)` on coordinates normalised by the image size. That is a
shift of 0.5 - A^-1's scale x 0.5 px from the pixel-centre mapping A^-1(u + 0.5, v + 0.5)
(1.5 px when a 512 px image is letterboxed to 128), and it is what the MediaPipe models saw:
with it cranio's landmarks agree with mediapipe's own to ~0.2 % of the inter-ocular distance
(benchmarks/results/vision_real_photos.md), without it by up to ~20 % on small faces. All functions take float32 tensors and avoid ops without an ONNX equivalent
(no matrix inverse, no atan2).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

# MediaPipe face_detection_front_detection_to_roi: scale 1.5, square on the long side,
# rotation from the right-eye -> left-eye line (keypoints 0 -> 1), target angle 0.
ROI_SCALE = 1.5
LANDMARK_INPUT = 192


def image_hw(image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(H, W) of an [H, W, 3] image as float32 scalars that stay dynamic when traced."""
    shp = torch._shape_as_tensor(image).to(torch.float32)
    return shp[0], shp[1]


def to_nchw_float(image: torch.Tensor) -> torch.Tensor:
    """uint8 [H, W, 3] -> float32 [1, 3, H, W] with values 0..255."""
    return image.permute(2, 0, 1).unsqueeze(0).to(torch.float32)


def invert_affine(a: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of affines [N, 2, 3]: det = p s - q r, the linear part [s, -q; -r, p] / det, the
    shift -(linear part x shift). Written on the [N, 6] rows at once (one Split, one Div), so that it exports
    to ~15 ONNX nodes rather than ~40 (each costs ONNX Runtime ~1-2 us, issue #13); the same float
    operations as entry by entry."""
    p, q, tx, r, s, ty = a.reshape(-1, 6).split(1, dim=-1)  # reshape, not flatten: ORT's Reshape {0, -1} fails on N = 0
    det = p * s - q * r
    lin = torch.cat([s, -q, -r, p], dim=-1) / det  # ip, iq, ir, is
    prod = lin * torch.cat([tx, ty, tx, ty], dim=-1)
    shift = -(prod[:, 0::2] + prod[:, 1::2])  # -(ip tx + iq ty), -(ir tx + is ty)
    return torch.cat([lin.reshape(-1, 2, 2), shift.unsqueeze(-1)], dim=-1)


def apply_affine(a: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Apply affines [N, 2, 3] to points [N or 1, P, 2]. Element-wise rather than MatMul, which
    onnxruntime refuses to broadcast when N = 0."""
    x, y = pts[..., 0], pts[..., 1]
    a = a.unsqueeze(1)  # [N, 1, 2, 3]
    u = a[..., 0, 0] * x + a[..., 0, 1] * y + a[..., 0, 2]
    v = a[..., 1, 0] * x + a[..., 1, 1] * y + a[..., 1, 2]
    return torch.stack([u, v], dim=-1)


def warp_crops(img: torch.Tensor, inv_affine: torch.Tensor, size: int, h: torch.Tensor,
               w: torch.Tensor, padding_mode: str) -> torch.Tensor:
    """Bilinear crops [N, 3, size, size] of img [1, 3, H, W]; inv_affine maps crop px -> image px.

    All N crops are sampled in one GridSample call on the single image (grid [1, N*size, size]),
    so memory does not grow with N x image size (an Expand of the image would copy it N times)."""
    n = inv_affine.shape[0]
    # MediaPipe's ImageToTensor (cv::warpAffine on pixel indices): crop pixel index (u, v) samples the
    # image at pixel index A^-1(u, v), i.e. at A^-1(u, v) + 0.5 in the contract's corner convention.
    # The grid is built by broadcasting a row and a column of indices (apply_affine's arithmetic, same
    # values): a folded size x size grid would add 4 x 147 kB of constants to each graph.
    c = torch.arange(size, dtype=torch.float32)
    xs, ys = c.reshape(1, 1, size), c.reshape(1, size, 1)
    a = inv_affine.unsqueeze(-1).unsqueeze(-1)  # [N, 2, 3, 1, 1]
    u = a[:, 0, 0] * xs + a[:, 0, 1] * ys + a[:, 0, 2] + 0.5
    v = a[:, 1, 0] * xs + a[:, 1, 1] * ys + a[:, 1, 2] + 0.5
    p = torch.stack([u, v], dim=-1)  # [N, size, size, 2]
    scale = torch.stack([2.0 / w, 2.0 / h])
    g = (p * scale - 1.0).reshape(1, n * size, size, 2)
    out = F.grid_sample(img, g, mode="bilinear", padding_mode=padding_mode, align_corners=False)
    return out.reshape(3, n, size, size).permute(1, 0, 2, 3)


def sample_crops(image: torch.Tensor, inv_affine: torch.Tensor, size: int, padding_mode: str,
                 axis_aligned: bool = False) -> torch.Tensor:
    """Bilinear crops [N, 3, size, size] float32 (0..255) of the uint8 image [H, W, 3]; inv_affine [N, 2, 3]
    maps crop px -> image px. The same sampling as :func:`warp_crops` (crop pixel index (u, v) reads image
    pixel index A^-1(u, v); "border" clamps to the edge pixels, "zeros" reads 0 outside), but only the
    crop's 4 x 3 x size^2 taps are read and cast: no transpose or cast of the whole image, and no
    GridSample (ONNX Runtime's runs at ~20 ns per sample). Cost is independent of the image size (issue
    #13). The coordinates skip GridSample's normalise / unnormalise round trip, so the crops differ from
    warp_crops' by float rounding only.

    The taps are four GatherElements over the flat image bytes with int32 indices, channel-major
    ([N, 3, size, size], no transpose): ONNX Runtime's GatherElements reads ~2 ns per byte, its Gather
    of 3-byte pixel rows ~9 ns per row, and its Resize (nearest) ~3.5 ns per byte. int32 indices hold
    images of up to 2^31 / 3 pixels (~715 Mpx, a 2 GB input; the runtimes hand over at most 2048 px a
    side). "border" is the landmarker's rotated crop (any affine); "zeros" with axis_aligned=True the
    detector's letterbox (scale and shift only: inv_affine[:, 0, 1] and [:, 1, 0] are taken as 0)."""
    if padding_mode == "border" and not axis_aligned:
        return _crops_border(image, inv_affine, size)
    if padding_mode == "zeros" and axis_aligned:
        return _crops_zeros_axis_aligned(image, inv_affine, size)
    raise ValueError(f"padding_mode {padding_mode!r} with axis_aligned={axis_aligned}: the graphs use "
                     "'border' (any affine) and 'zeros' (axis-aligned)")


def _weighted_taps(flat: torch.Tensor, taps) -> torch.Tensor:
    """sum of gather(flat, index) * weight over the 4 (index [N, 3, S, S] int32, weight [N, 1, S, S]) taps,
    tap by tap (one gather of all four taps is slower: its [4, N, 3, S, S] temporaries leave the cache);
    the weights broadcast over the channel axis (ONNX Runtime's broadcasting is slow when the broadcast
    axis is the innermost one)."""
    out = None
    for idx, wgt in taps:
        term = torch.gather(flat, 0, idx.reshape(-1)).reshape_as(idx).to(torch.float32) * wgt
        out = term if out is None else out + term
    return out


def _crops_border(image: torch.Tensor, inv_affine: torch.Tensor, size: int) -> torch.Tensor:
    """sample_crops for any affine, taps outside the image clamped to its edge. x and y are computed
    together as [N, 2, S, S] (each operation once for both axes, ~15 fewer ONNX nodes than axis by axis),
    with the arithmetic of the per-axis form. The lower tap is clamped to W - 2 (H - 2), so that the upper
    one is always lower + 1 (+ 3 bytes, + one row): at the last column x = W - 1 gives x0 = W - 2 and
    fx = 1, the same value as x0 = W - 1, fx = 0 (the zero-weight terms add exact zeros). Images one pixel
    wide (high) step by 0 instead."""
    shp = torch._shape_as_tensor(image)
    hi, wi = shp[0], shp[1]  # int64
    lim = (torch.stack([wi, hi]).to(torch.float32) - 1.0).reshape(1, 2, 1, 1)  # last pixel index, x then y
    lim0 = torch.clamp(lim - 1.0, min=0.0)
    c = torch.arange(size, dtype=torch.float32)
    xs, ys = c.reshape(1, 1, 1, size), c.reshape(1, 1, size, 1)
    a0, a1, a2 = inv_affine.unsqueeze(-1).split(1, dim=2)  # [N, 2, 1, 1]: the columns of A^-1
    p = a0 * xs + a1 * ys + a2  # [N, 2, S, S] image pixel index, x then y
    p = torch.minimum(torch.clamp(p, min=0.0), lim)
    p0 = torch.minimum(torch.floor(p), lim0)
    f = p - p0
    g = 1.0 - f
    w3 = (wi * 3).to(torch.int32)
    offs = p0.to(torch.int32) * torch.stack([torch.full_like(w3, 3), w3]).reshape(1, 2, 1, 1)
    ox, oy = offs.split(1, dim=1)
    base = (oy + ox) + torch.arange(3, dtype=torch.int32).reshape(1, 3, 1, 1)  # [N, 3, S, S] tap (x0, y0)
    dx = torch.clamp(wi - 1, max=1).to(torch.int32) * 3
    dy = torch.clamp(hi - 1, max=1).to(torch.int32) * w3
    fx, fy = f.split(1, dim=1)
    gx, gy = g.split(1, dim=1)
    return _weighted_taps(image.reshape(-1), ((base, gy * gx), (base + dx, gy * fx), (base + dy, fy * gx),
                                              (base + (dx + dy), fy * fx)))


def _crops_zeros_axis_aligned(image: torch.Tensor, inv_affine: torch.Tensor, size: int) -> torch.Tensor:
    """sample_crops for scale + shift affines, taps outside the image weighted 0: coordinates, clamps and
    weights per column ([N, 2, S]: both taps of each column) and per row, broadcast only in the index sum
    and the weight products."""
    shp = torch._shape_as_tensor(image)
    hi, wi = shp[0], shp[1]  # int64
    c = torch.arange(size, dtype=torch.float32)
    d = torch.tensor([0.0, 1.0]).reshape(1, 2, 1)

    def axis(scale, shift, last):  # [N, 1, 1] each -> tap indices [N, 2, S] (clamped, int32), weights [N, 2, S]
        t = scale * c + shift
        t0 = torch.floor(t)
        f = t - t0
        taps = t0 + d
        inside = ((taps >= 0) & (taps <= last)).to(torch.float32)
        return torch.minimum(torch.clamp(taps, min=0.0), last).to(torch.int32), torch.cat([1.0 - f, f], dim=1) * inside

    inv = inv_affine.unsqueeze(-1)  # [N, 2, 3, 1]
    xt, wx = axis(inv[:, 0, 0:1], inv[:, 0, 2:3], wi.to(torch.float32) - 1.0)
    yt, wy = axis(inv[:, 1, 1:2], inv[:, 1, 2:3], hi.to(torch.float32) - 1.0)
    cols = (xt * 3).unsqueeze(2) + torch.arange(3, dtype=torch.int32).reshape(1, 1, 3, 1)  # [N, 2, 3, S]
    rows = (yt * (wi * 3).to(torch.int32)).unsqueeze(-1)  # [N, 2, S, 1]
    wx, wy = wx.unsqueeze(2), wy.unsqueeze(-1)  # [N, 2, 1, S], [N, 2, S, 1]
    return _weighted_taps(image.reshape(-1), [(rows[:, i:i + 1] + cols[:, j].unsqueeze(2), wy[:, i:i + 1] * wx[:, j:j + 1])
                                              for i in range(2) for j in range(2)])


def letterbox_affine(h: torch.Tensor, w: torch.Tensor, size: int) -> torch.Tensor:
    """[1, 2, 3] affine image px -> size x size detector input: the image centred in a square of
    side max(H, W) (zero padding), scaled to `size` (MediaPipe keep_aspect_ratio letterbox)."""
    side = torch.maximum(h, w)
    s = size / side
    zero = torch.zeros_like(s)
    tx = s * (side - w) * 0.5
    ty = s * (side - h) * 0.5
    return torch.stack([torch.stack([s, zero, tx]), torch.stack([zero, s, ty])]).unsqueeze(0)


def letterbox_inverse(h: torch.Tensor, w: torch.Tensor, size: int) -> torch.Tensor:
    """invert_affine(letterbox_affine(h, w, size)) [1, 2, 3] from the scalars, without building and inverting the
    [1, 2, 3] affine (~30 ONNX nodes fewer): with q = r = 0 the closed form reduces exactly to 1 / s as
    s / (s s), and the shift to -(that x the letterbox shift); the same float values."""
    side = torch.maximum(h, w)
    s = size / side
    ip = s / (s * s)
    shift = -(ip * (torch.stack([s * (side - w), s * (side - h)]) * 0.5))  # -(ip tx), -(ip ty)
    zero = torch.zeros_like(ip)
    return torch.stack([torch.stack([ip, zero, shift[0]]), torch.stack([zero, ip, shift[1]])]).unsqueeze(0)


def face_roi_affine(boxes: torch.Tensor, keypoints: torch.Tensor,
                    size: int = LANDMARK_INPUT, scale: float = ROI_SCALE) -> torch.Tensor:
    """Landmarker ROI affines [N, 2, 3] (image px -> size x size crop px) from detections in image px.

    MediaPipe's rules: centre = box centre; side = scale * max(box width, box height) (square_long);
    rotation = angle of the line right eye (kp 0) -> left eye (kp 1), so the crop shows the eyes
    level. The crop x axis runs along that eye line. Written on [N, 2] pairs (x, y together): the same
    float operations as coordinate by coordinate, in fewer ONNX nodes (issue #13)."""
    centre = (boxes[:, 0:2] + boxes[:, 2:4]) * 0.5  # cx, cy
    extent = boxes[:, 2:4] - boxes[:, 0:2]
    side = torch.maximum(extent[:, 0:1], extent[:, 1:2]) * scale  # [N, 1]
    d = keypoints[:, 1, :] - keypoints[:, 0, :]
    dd = d * d
    norm = torch.sqrt(dd[:, 0:1] + dd[:, 1:2])  # no ReduceSum: ORT mis-shapes it on N = 0
    # coincident eyes: angle 0 as atan2(0, 0) in MediaPipe (arithmetic, no *_like ops, whose
    # traced shapes would be frozen)
    degenerate = (norm <= 0).to(torch.float32)
    cs = d / (norm + degenerate) + degenerate * torch.tensor([1.0, 0.0])  # cos, sin
    k = size / side
    row0 = k * cs  # a = k cos, b = k sin
    row1 = k * cs.flip(1) * torch.tensor([-1.0, 1.0])  # c = -k sin, e = k cos
    lin = torch.stack([row0, row1], dim=1)  # [N, 2, 2]
    prod = lin * centre[:, None, :]
    shift = size * 0.5 - (prod[..., 0] + prod[..., 1])  # tx = half - (a cx + b cy), ty = half - (c cx + e cy)
    return torch.cat([lin, shift.unsqueeze(-1)], dim=-1)
