"""Closed-form face fit on the canonical-mesh stand-in face model: exactness and robustness."""
import math

import pytest
import torch

from cranio_export.face_fit.closed_form import ClosedFormConfig, ClosedFormFit
from cranio_export.face_fit.face_model_arrays import FaceDecoder
from cranio_export.face_fit.rotations import (axis_angle_to_matrix, matrix_to_axis_angle,
                                              nearest_rotation, rotation_angle_deg)
from cranio_export.face_fit.stand_in import build_stand_in
from cranio_export.face_fit.synthetic import SyntheticConfig, SyntheticFaces, clean

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model():
    arrays = build_stand_in(num_shape=12, num_expression=4)
    return arrays, FaceDecoder(arrays)


def weak_perspective_batch(dec, n, seed):
    syn = SyntheticFaces(dec, clean(SyntheticConfig()))
    b = syn.sample(n, torch.Generator().manual_seed(seed))
    x = dec(b["shape"], b["expression"], b["jaw"])
    b["landmarks"] = b["scale"][:, :, None] * (x @ b["rotation_matrix"].transpose(1, 2)) + b["translation"][:, None]
    return b


def test_rotation_helpers_roundtrip_including_half_turn():
    aa = torch.randn(200, 3, dtype=torch.float64) * 1.2
    aa = torch.cat([aa, torch.tensor([[math.pi, 0, 0], [0, 0, 0], [1e-9, 0, 0]], dtype=torch.float64)])
    r = axis_angle_to_matrix(aa)
    back = axis_angle_to_matrix(matrix_to_axis_angle(r))
    assert (back - r).abs().max() < 1e-9
    frontal = torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    assert torch.allclose(matrix_to_axis_angle(frontal[None]).abs(), torch.tensor([[math.pi, 0, 0]]), atol=1e-5)


def test_nearest_rotation_matches_svd():
    h = torch.randn(100, 3, 3, dtype=torch.float64)
    u, _, vh = torch.linalg.svd(h)
    ok = torch.det(u @ vh) > 0
    assert (nearest_rotation(h)[ok] - (u @ vh)[ok]).abs().max() < 1e-10
    assert torch.allclose(torch.det(nearest_rotation(h)), torch.ones(100, dtype=torch.float64))


def test_recovers_parameters_from_noiseless_weak_perspective(model):
    arrays, dec = model
    b = weak_perspective_batch(dec, 64, seed=1)
    fit = ClosedFormFit(arrays, ClosedFormConfig(noise_mm=1e-3, robust_mm=1e6))
    with torch.no_grad():
        o = fit(b["landmarks"])
    assert (o["shape"] - b["shape"]).abs().max() < 2e-3
    assert (o["expression"] - b["expression"]).abs().max() < 2e-3
    assert (o["jaw"] - b["jaw"]).abs().max() < 1e-4
    assert rotation_angle_deg(o["rotation_matrix"].double(), b["rotation_matrix"].double()).max() < 0.01
    assert ((o["scale"] / b["scale"]) - 1).abs().max() < 1e-5
    assert (o["translation"] - b["translation"]).abs().max() < 1e-2 * b["iod_px"].min()
    assert torch.allclose(axis_angle_to_matrix(o["rotation"]), o["rotation_matrix"], atol=1e-5)


def test_dropped_points_are_ignored_and_outliers_downweighted(model):
    arrays, dec = model
    b = weak_perspective_batch(dec, 32, seed=2)
    fit = ClosedFormFit(arrays, ClosedFormConfig(noise_mm=1e-2, robust_mm=2.0))
    lm = b["landmarks"].clone()
    g = torch.Generator().manual_seed(3)
    drop = torch.rand(32, 468, generator=g) < 0.1
    lm[drop] = float("nan")
    gross = (torch.rand(32, 468, generator=g) < 0.05) & ~drop
    lm[gross] += 0.3 * b["iod_px"][:, None, None].expand(32, 468, 3)[gross]
    with torch.no_grad():
        o = fit(lm)
    assert torch.isfinite(o["shape"]).all()
    assert rotation_angle_deg(o["rotation_matrix"], b["rotation_matrix"]).max() < 0.5
    err = (dec(o["shape"], o["expression"], o["jaw"]) - dec(b["shape"], b["expression"], b["jaw"])).norm(dim=-1)
    assert err.mean() < 0.5  # mm, vs ~3 mm RMS shape variation
