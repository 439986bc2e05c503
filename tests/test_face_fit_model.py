"""The face fit's decoder and synthetic camera agree with the contract and the anatomy FaceModel."""
import math

import torch

from cranio_export.anatomy.face_model import FaceModel
from cranio_export.face_fit.face_model_arrays import FaceDecoder, FaceModelArrays
from cranio_export.face_fit.rotations import euler_camera
from cranio_export.face_fit.stand_in import build_stand_in
from cranio_export.face_fit.synthetic import SyntheticConfig, SyntheticFaces, clean

torch.set_num_threads(1)


def test_decoder_matches_anatomy_face_model():
    a = build_stand_in(num_shape=8, num_expression=3)
    ours = FaceDecoder(a)
    theirs = FaceModel(a.mean, a.shape_basis, a.expression_basis, a.jaw_weights, a.jaw_hinge)
    g = torch.Generator().manual_seed(0)
    shape, expr, jaw = torch.randn(5, 8, generator=g), torch.randn(5, 3, generator=g), torch.rand(5, 1, generator=g) * 0.4
    assert (ours(shape, expr, jaw) - theirs(shape, expr, jaw)).abs().max() < 1e-4


def test_jaw_opening_moves_chin_down():
    a = build_stand_in()
    dec = FaceDecoder(a)
    z = torch.zeros(1, a.num_shape), torch.zeros(1, a.num_expression)
    closed, opened = dec(*z, torch.zeros(1, 1)), dec(*z, torch.full((1, 1), 0.3))
    assert opened[0, 152, 1] < closed[0, 152, 1] - 5.0   # chin (152) drops by > 5 mm
    assert torch.allclose(opened[0, 10], closed[0, 10])  # forehead stays


def test_camera_conventions():
    frontal = euler_camera(torch.zeros(1), torch.zeros(1), torch.zeros(1))[0]
    assert torch.allclose(frontal, torch.diag(torch.tensor([1.0, -1.0, -1.0])))
    a = build_stand_in()
    dec = FaceDecoder(a)
    syn = SyntheticFaces(dec, clean(SyntheticConfig(yaw_deg=0, pitch_deg=0, roll_deg=0)))
    b = syn.sample(4, torch.Generator().manual_seed(1))
    lm = b["landmarks"]
    assert (lm[:, 263, 0] > lm[:, 33, 0]).all()         # subject's left eye on the image right
    assert (lm[:, 10, 1] < lm[:, 152, 1]).all()         # forehead above chin (y down)
    assert (lm[:, 4, 2] < lm[:, 234, 2]).all()          # nose closer than the cheek edge (smaller z)
    turned = SyntheticFaces(dec, clean(SyntheticConfig(yaw_deg=30, yaw_min_deg=30, pitch_deg=0, roll_deg=0)))
    t = turned.sample(64, torch.Generator().manual_seed(2))
    nose_shift = (t["landmarks"][:, 4, 0] - t["landmarks"][:, 168, 0]) * torch.sign(t["yaw"])
    assert (nose_shift > 0).all()                       # yaw > 0 turns the nose to the image right
    assert torch.allclose(t["yaw"].abs(), torch.full((64,), math.radians(30)))


def test_arrays_validation_names_the_problem():
    a = build_stand_in()
    d = a.as_dict()
    d.pop("jaw_hinge")
    try:
        FaceModelArrays.from_mapping(d, "x.npz")
    except KeyError as e:
        assert "jaw_hinge" in str(e) and "x.npz" in str(e)
    else:
        raise AssertionError("missing array not reported")
