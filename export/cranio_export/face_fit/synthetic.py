"""Synthetic landmark observations of the face model, for training and evaluating the face fit.

Each sample: an identity (from the population's own split, or drawn from the model prior), an
expression and jaw opening, a head pose (yaw +-45 deg, pitch +-30, roll +-45), a phone camera
(35 mm-equivalent focal length 22-80 mm, i.e. main, front and portrait lenses; 480-2000 px short
side), the head at 25-150 cm placed anywhere in the central part of the frame, a true perspective
projection into MediaPipe-style image coordinates (x, y px with the pixel-corner convention, z =
relative depth in the same pixel scale, smaller = closer), then landmarker-like errors: Gaussian
noise as a fraction of the inter-ocular distance (IOD, outer eye corners), more on self-occluded
points, a smooth per-face systematic offset field, gross errors under a random occluder (hand,
hair, glasses), and dropped points (NaN) that a caller may pass when it knows points are missing.

The noise levels follow the landmarker's measurement in benchmarks/results/vision_eval.md
(section 3): jitter sigma 0.47 % IOD per coordinate on a large face (60 px IOD) up to 3.1 % on a
small one (34 px), z about the same, plus a per-face smooth systematic error of about 2.3 % IOD
(half the flip disagreement). Each synthetic face draws its jitter log-uniformly in 0.4-3 % IOD
and its systematic offset uniformly in 0.5-3.5 % IOD (RMS over landmarks).

Ground truth pose is the weak-perspective pose that is exact at the reference point (the centroid
of the mean face): scale = f / depth of that point, translation such that it projects exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from .face_model_arrays import FaceDecoder, inter_ocular_px
from .rotations import euler_camera

SENSOR_DIAGONAL_35MM = 43.27  # mm: the 35 mm-equivalent focal length refers to this diagonal


@dataclass(frozen=True)
class SyntheticConfig:
    yaw_deg: float = 45.0
    yaw_min_deg: float = 0.0         # |yaw| is uniform in [yaw_min_deg, yaw_deg]
    pitch_deg: float = 30.0
    roll_deg: float = 45.0
    focal_eq_mm: tuple[float, float] = (22.0, 80.0)      # log-uniform
    distance_mm: tuple[float, float] = (250.0, 1500.0)   # log-uniform, to the face centroid
    image_short_px: tuple[float, float] = (480.0, 2000.0)
    offset_frac: float = 0.25        # face centre within +-25% of the frame around the centre
    noise_iod: tuple[float, float] = (0.004, 0.03)   # jitter SD per coordinate, fraction of IOD (log-uniform)
    systematic_iod: tuple[float, float] = (0.005, 0.035)  # smooth per-face offset field, RMS, fraction of IOD
    noise_z_factor: float = 1.0      # z jitter relative to x, y (measured: 0.7-1.3)
    self_occluded_factor: float = 2.0
    p_occluder: float = 0.2
    occluder_radius_iod: tuple[float, float] = (0.2, 0.6)
    occluder_noise_iod: float = 0.08
    p_drop: float = 0.05
    drop_fraction: tuple[float, float] = (0.02, 0.2)
    expression_max: float = 1.0
    p_expression_active: float = 0.35
    p_neutral: float = 0.3           # fraction of faces with (near) neutral expression
    p_mouth_closed: float = 0.5
    jaw_open_max: float = 0.45       # rad
    p_pool: float = 0.5              # fraction of identities taken from the given pool
    z_scale: tuple[float, float] = (0.9, 1.05)  # landmarker z / x scale ratio (uniform; 0.93-1.0 measured on the fixture photos)


def clean(cfg: SyntheticConfig) -> SyntheticConfig:
    """The same geometry with no landmark errors (for exactness tests)."""
    return replace(cfg, noise_iod=(0.0, 0.0), systematic_iod=(0.0, 0.0), p_occluder=0.0, p_drop=0.0,
                   self_occluded_factor=1.0)


@dataclass
class SyntheticFaces:
    decoder: FaceDecoder
    cfg: SyntheticConfig = field(default_factory=SyntheticConfig)
    identities: np.ndarray | None = None      # [S,K] shape coefficients to draw identities from
    normals: np.ndarray | None = None          # [468,3] mean-face vertex normals (head frame)

    def __post_init__(self) -> None:
        self.ref_point = self.decoder.mean.mean(0)  # [3] mm, head frame

    def sample(self, n: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
        cfg, dec = self.cfg, self.decoder
        k, e = dec.num_shape, dec.num_expression
        u = lambda *s: torch.rand(*s, generator=gen)  # noqa: E731
        g = lambda *s: torch.randn(*s, generator=gen)  # noqa: E731

        shape = g(n, k)
        if self.identities is not None and len(self.identities) and cfg.p_pool > 0:
            pool = torch.as_tensor(self.identities, dtype=torch.float32)
            idx = torch.randint(0, len(pool), (n,), generator=gen)
            take = u(n) < cfg.p_pool
            shape = torch.where(take[:, None], pool[idx], shape)
        # the face model's expressions are one-sided actions (1 = the full action): each is
        # active with some probability at a uniform strength, plus a little jitter
        active = u(n, e) < cfg.p_expression_active
        expr = torch.where(active, u(n, e) * cfg.expression_max, torch.zeros(n, e)) + 0.03 * g(n, e)
        expr = expr * torch.where(u(n) < cfg.p_neutral, 0.1, 1.0)[:, None]
        jaw_closed = g(n).abs() * 0.02
        jaw_open = u(n) * cfg.jaw_open_max
        jaw = torch.where(u(n) < cfg.p_mouth_closed, jaw_closed, jaw_open)[:, None]

        rad = math.pi / 180.0
        sign = torch.where(u(n) < 0.5, -1.0, 1.0)
        yaw = sign * (cfg.yaw_min_deg + u(n) * (cfg.yaw_deg - cfg.yaw_min_deg)) * rad
        pitch = (u(n) * 2 - 1) * cfg.pitch_deg * rad
        roll = (u(n) * 2 - 1) * cfg.roll_deg * rad
        rot = euler_camera(yaw, pitch, roll)

        def log_uniform(lo_hi):
            lo, hi = math.log(lo_hi[0]), math.log(lo_hi[1])
            return torch.exp(lo + u(n) * (hi - lo))

        short = cfg.image_short_px[0] + u(n) * (cfg.image_short_px[1] - cfg.image_short_px[0])
        portrait = u(n) < 0.5
        width = torch.where(portrait, short, short * 4 / 3)
        height = torch.where(portrait, short * 4 / 3, short)
        focal = log_uniform(cfg.focal_eq_mm) / SENSOR_DIAGONAL_35MM * torch.sqrt(width ** 2 + height ** 2)
        depth = log_uniform(cfg.distance_mm)
        depth = torch.maximum(depth, focal * 220.0 / short)  # the whole face (~20 cm) stays in frame
        scale = focal / depth
        u_ref = width * (0.5 + (u(n) * 2 - 1) * cfg.offset_frac)
        v_ref = height * (0.5 + (u(n) * 2 - 1) * cfg.offset_frac)

        verts = dec(shape, expr, jaw)                                   # [n,468,3] head mm
        ref_cam = torch.stack([(u_ref - width / 2) / focal * depth, (v_ref - height / 2) / focal * depth,
                               depth], -1)
        t_cam = ref_cam - (rot @ self.ref_point)                         # [n,3] mm
        cam = verts @ rot.transpose(1, 2) + t_cam[:, None, :]
        zc = cam[..., 2]
        z_scale = cfg.z_scale[0] + u(n) * (cfg.z_scale[1] - cfg.z_scale[0])
        z_off = (u(n) * 2 - 1) * 50.0
        lm = torch.stack([focal[:, None] * cam[..., 0] / zc + (width / 2)[:, None],
                          focal[:, None] * cam[..., 1] / zc + (height / 2)[:, None],
                          (z_scale * scale)[:, None] * (zc - depth[:, None]) + z_off[:, None]], -1)
        iod = inter_ocular_px(lm)
        translation = torch.stack([u_ref, v_ref, z_off], -1) - scale[:, None] * (rot @ self.ref_point)

        lm = lm + self._errors(lm, rot, iod, gen)
        return {"landmarks": lm.float(), "shape": shape, "expression": expr, "jaw": jaw,
                "rotation_matrix": rot, "translation": translation, "scale": scale[:, None],
                "iod_px": iod, "depth_mm": depth, "focal_px": focal,
                "yaw": yaw, "pitch": pitch, "roll": roll}

    def _errors(self, lm: torch.Tensor, rot: torch.Tensor, iod: torch.Tensor,
                gen: torch.Generator) -> torch.Tensor:
        cfg = self.cfg
        n, v = lm.shape[:2]
        u = lambda *s: torch.rand(*s, generator=gen)  # noqa: E731
        lo, hi = cfg.noise_iod
        level = lo * (hi / lo) ** u(n) if lo > 0 else lo + (hi - lo) * u(n)
        sd = (level * iod)[:, None].expand(n, v).clone()
        if self.normals is not None and cfg.self_occluded_factor != 1.0:
            nrm = torch.as_tensor(self.normals, dtype=torch.float32) @ rot.transpose(1, 2)
            sd = torch.where(nrm[..., 2] > 0, sd * cfg.self_occluded_factor, sd)  # facing away
        axis_sd = torch.tensor([1.0, 1.0, cfg.noise_z_factor])
        err = torch.randn(n, v, 3, generator=gen) * sd[..., None] * axis_sd
        lo, hi = cfg.systematic_iod
        if hi > 0:  # smooth field: 4 Gaussian bumps (radius 0.6 IOD) centred on random landmarks
            centres = lm[torch.arange(n)[:, None], torch.randint(0, v, (n, 4), generator=gen), :2]
            d2 = ((lm[:, :, None, :2] - centres[:, None]) ** 2).sum(-1)          # [n,v,4]
            bumps = torch.exp(-d2 / (2 * (0.6 * iod[:, None, None]) ** 2))
            field = bumps @ torch.randn(n, 4, 3, generator=gen)                  # [n,v,3]
            field = field - field.mean(1, keepdim=True)
            rms = torch.sqrt((field ** 2).sum(-1).mean(1, keepdim=True) / 3).clamp(min=1e-9)
            amp = (lo + (hi - lo) * u(n)) * iod
            err = err + field / rms[..., None] * amp[:, None, None]
        if cfg.p_occluder > 0 or cfg.p_drop > 0:
            centre = lm[torch.arange(n), torch.randint(0, v, (n,), generator=gen), :2]
            lo, hi = cfg.occluder_radius_iod
            radius = (lo + u(n) * (hi - lo)) * iod
            inside = ((lm[..., :2] - centre[:, None]) ** 2).sum(-1) < radius[:, None] ** 2
            occluded = inside & (u(n) < cfg.p_occluder)[:, None]
            bias = torch.randn(n, 1, 3, generator=gen) * (cfg.occluder_noise_iod * iod)[:, None, None]
            gross = torch.randn(n, v, 3, generator=gen) * (cfg.occluder_noise_iod * iod)[:, None, None]
            err = torch.where(occluded[..., None], err + bias + gross, err)
            lo, hi = cfg.drop_fraction
            frac = lo + u(n) * (hi - lo)
            dropped = (u(n, v) < frac[:, None]) & (u(n) < cfg.p_drop)[:, None]
            err = torch.where(dropped[..., None], torch.full_like(err, float("nan")), err)
        return err
