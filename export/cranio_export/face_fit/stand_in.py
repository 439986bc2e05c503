"""A stand-in face model for tests and development before the anatomy build exists.

MediaPipe's canonical mesh (mm, already in head-frame axes) as the mean, with smooth polynomial
deformation fields as the identity basis, a few localised expression modes (lips, brows, lids) and
jaw weights that make everything below the lip line follow the mandible about a condylar hinge.
It is not the project's face model (that one comes from the paired population); it only has the
same array layout so the fit can be built and tested without it.
"""
from __future__ import annotations

import numpy as np

from .face_model_arrays import FaceModelArrays


def build_stand_in(num_shape: int = 20, num_expression: int = 6, seed: int = 0) -> FaceModelArrays:
    from cranio_export.anatomy.canonical_face import load_canonical

    v, _ = load_canonical()
    v = v.astype(np.float64)
    v[:, 2] += 80.0  # rough porion-midpoint origin: ~8 cm behind the tip of the nose's base
    rng = np.random.default_rng(seed)
    p = v / 80.0
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    monomials = [np.ones_like(x), x, y, z, x * x, y * y, z * z, x * y, y * z, x * z,
                 x * x * y, y * y * y, z * z * y, x * x * z]
    m = np.stack(monomials, 1)  # [468, M]
    # Infinitesimal similarity motions of the mean (translation, rotation, scale): a mode along them
    # would be indistinguishable from pose, so the stand-in's modes are made orthogonal to them.
    c = v - v.mean(0)
    sim = [np.tile(np.eye(3)[i], (len(v), 1)) for i in range(3)]
    sim += [np.cross(np.eye(3)[i], c) for i in range(3)] + [c]
    q, _ = np.linalg.qr(np.stack([s.ravel() for s in sim], 1))
    basis = []
    for k in range(num_shape):
        coef = rng.normal(size=(m.shape[1], 3))
        d = m @ coef
        d -= d.mean(0)
        # keep left/right symmetry for most modes: faces vary mostly symmetrically
        if k % 4 != 3:
            mirrored = d.copy()
            flip = _flip(v)
            mirrored = mirrored[flip] * np.array([-1.0, 1.0, 1.0])
            d = 0.5 * (d + mirrored)
        d = (d.ravel() - q @ (q.T @ d.ravel())).reshape(d.shape)
        d *= (3.0 / (1.0 + 0.25 * k)) / np.sqrt((d * d).sum(1).mean())  # RMS mm per unit coefficient
        basis.append(d)
    shape_basis = np.stack(basis).astype(np.float32)

    def bump(centre, radius):
        r2 = ((v - v[centre]) ** 2).sum(1)
        return np.exp(-r2 / (2 * radius ** 2))[:, None]

    up, down, fwd = np.array([0, 1.0, 0]), np.array([0, -1.0, 0]), np.array([0, 0, 1.0])
    flip = _flip(v)
    smile = bump(61, 12) * (np.array([-1.0, 0.6, 0]) * 3) + bump(291, 12) * (np.array([1.0, 0.6, 0]) * 3)
    pucker = (bump(0, 10) + bump(17, 10)) * fwd * 4 + bump(61, 10) * np.array([1.0, 0, 0]) * 2 \
        + bump(291, 10) * np.array([-1.0, 0, 0]) * 2
    brow = (bump(105, 15) + bump(334, 15)) * up * 4
    frown = (bump(55, 10) * np.array([1.0, -0.5, 0]) + bump(285, 10) * np.array([-1.0, -0.5, 0])) * 3
    blink = (bump(159, 5) + bump(386, 5)) * down * 3
    lip_press = bump(13, 8) * down * 2 + bump(14, 8) * up * 2
    modes = [smile, pucker, brow, frown, blink, lip_press]
    while len(modes) < num_expression:
        c = int(rng.integers(0, 468))
        modes.append(bump(c, 12) * rng.normal(size=3) * 2 + bump(flip[c], 12) * rng.normal(size=3) * 2)
    expression_basis = np.stack(modes[:num_expression]).astype(np.float32)

    lip_line = 0.5 * (v[13, 1] + v[14, 1])
    w = 1.0 / (1.0 + np.exp(-(lip_line - v[:, 1]) / 3.0))
    w *= np.clip((v[:, 2] - 20.0) / 30.0, 0.0, 1.0)  # points near the ears stay with the skull
    # condyles sit just in front of and below the tragion (vertex 234 / 454 lie near the ears)
    hinge = np.array([[0.0, v[234, 1] - 10.0, v[234, 2] + 10.0], [1.0, 0.0, 0.0]])
    return FaceModelArrays(mean=v.astype(np.float32), shape_basis=shape_basis,
                           expression_basis=expression_basis, jaw_weights=w.astype(np.float32),
                           jaw_hinge=hinge.astype(np.float32))


def _flip(v: np.ndarray) -> np.ndarray:
    mirrored = v * np.array([-1.0, 1.0, 1.0])
    d = ((mirrored[:, None, :] - v[None, :, :]) ** 2).sum(-1)
    return d.argmin(1)
