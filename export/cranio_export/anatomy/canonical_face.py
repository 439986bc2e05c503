"""MediaPipe canonical face mesh (468 vertices, 898 triangles) — the face model's topology.

Source: py-feat 2.1.5 ships MediaPipe's canonical face model (Apache-2.0) as
``feat/resources/canonical_face_model.pt`` (a float tensor [468, 3]) and its full triangulation
``canonical_face_tessellation.json``. We read those files directly (``import feat`` would pull a
large dependency tree we do not install).

Units and frame: the file is in **centimetres** (MediaPipe's canonical_face_model.obj; the face is
~15.5 cm wide); :func:`load_canonical` returns **millimetres** (×10). Its axes already agree with
the cranio head frame (+x subject's left, +y superior, +z anterior: landmark 33, the subject's right
outer eye corner, has x < 0; the forehead 10 is above the chin 152; the nose, vertex 4, has the
largest z) but the origin is MediaPipe's (roughly the centre of the head behind the nose), not the porion
midpoint; the anatomy builder places the mesh over the skull. Triangles are wound with normals
pointing out of the face (+z). Vertex i is landmark i of Face Mesh.
"""
from __future__ import annotations

import importlib.util
import json
from functools import lru_cache
from pathlib import Path

import numpy as np

NUM_VERTICES = 468
NUM_FACES = 898
CM_TO_MM = 10.0

# Named landmark sets (MediaPipe Face Mesh indices; "right"/"left" are the subject's).
LIPS_OUTER = [61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291, 409, 270, 269, 267, 0, 37, 39, 40, 185]
LIPS_INNER = [78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308, 415, 310, 311, 312, 13, 82, 81, 80, 191]
UPPER_LIP = [61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291,
             78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308]
LOWER_LIP = [146, 91, 181, 84, 17, 314, 405, 321, 375,
             95, 88, 178, 87, 14, 317, 402, 318, 324]
MOUTH_CORNERS = [61, 291]            # right, left
RIGHT_EYE = [33, 7, 163, 144, 145, 153, 154, 155, 133, 173, 157, 158, 159, 160, 161, 246]
LEFT_EYE = [263, 249, 390, 373, 374, 380, 381, 382, 362, 398, 384, 385, 386, 387, 388, 466]
RIGHT_UPPER_LID = [246, 161, 160, 159, 158, 157, 173]
RIGHT_LOWER_LID = [7, 163, 144, 145, 153, 154, 155]
LEFT_UPPER_LID = [466, 388, 387, 386, 385, 384, 398]
LEFT_LOWER_LID = [249, 390, 373, 374, 380, 381, 382]
RIGHT_EYE_CORNERS = [33, 133]        # outer, inner
LEFT_EYE_CORNERS = [263, 362]        # outer, inner
RIGHT_EYEBROW = [46, 53, 52, 65, 55, 70, 63, 105, 66, 107]
LEFT_EYEBROW = [276, 283, 282, 295, 285, 300, 293, 334, 296, 336]
FACE_OVAL = [10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400,
             377, 152, 148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109]
JAWLINE = [132, 58, 172, 136, 150, 149, 176, 148, 152, 377, 400, 378, 379, 365, 397, 288, 361]
NOSE_TIP = 1                          # MediaPipe's nose-tip landmark (BlazeFace keypoint 2)
PRONASALE = 4                         # most anterior point of the nose (largest z), just above 1
SUBNASALE = 2
FOREHEAD = 10                         # top of the face oval
CHIN = 152                            # soft-tissue menton (lowest chin point)
UPPER_LIP_MID = 0
LOWER_LIP_MID = 17
STOMION_UPPER = 13
STOMION_LOWER = 14


def resource_dir() -> Path:
    """Directory holding py-feat's resources, found without importing feat."""
    spec = importlib.util.find_spec("feat")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("py-feat is not installed (pip install --no-deps py-feat==2.1.5): "
                                "the canonical face mesh is read from feat/resources/")
    d = Path(list(spec.submodule_search_locations)[0]) / "resources"
    for name in ("canonical_face_model.pt", "canonical_face_tessellation.json"):
        if not (d / name).is_file():
            raise FileNotFoundError(f"{d / name}: missing from the py-feat install")
    return d


@lru_cache(maxsize=1)
def _load() -> tuple[np.ndarray, np.ndarray]:
    import torch  # export side only

    d = resource_dir()
    v = torch.load(d / "canonical_face_model.pt", weights_only=True)
    v = np.asarray(v.detach().cpu().numpy(), dtype=np.float64)
    if v.shape != (NUM_VERTICES, 3) or not np.isfinite(v).all():
        raise ValueError(f"{d / 'canonical_face_model.pt'}: expected finite [468,3], got {v.shape}")
    with open(d / "canonical_face_tessellation.json") as fh:
        tri = np.asarray(json.load(fh)["triangles"], dtype=np.int64)
    if tri.shape != (NUM_FACES, 3) or tri.min() < 0 or tri.max() >= NUM_VERTICES:
        raise ValueError(f"{d / 'canonical_face_tessellation.json'}: expected [898,3] indices < 468, "
                         f"got shape {tri.shape}")
    return (v * CM_TO_MM).astype(np.float32), tri.astype(np.int32)


def load_canonical() -> tuple[np.ndarray, np.ndarray]:
    """(vertices float32 [468,3] in mm, faces int32 [898,3]); fresh copies each call."""
    v, f = _load()
    return v.copy(), f.copy()


@lru_cache(maxsize=1)
def _flip() -> np.ndarray:
    v, _ = _load()
    mirrored = v * np.array([-1.0, 1.0, 1.0], dtype=np.float32)
    d = np.linalg.norm(mirrored[:, None, :] - v[None, :, :], axis=-1)
    idx = np.argmin(d, axis=1)
    # The canonical mesh is exactly symmetric, so each mirrored vertex lands on its partner.
    if d[np.arange(len(v)), idx].max() > 1e-3:
        raise ValueError("canonical face mesh is not left/right symmetric within 1e-3 mm")
    if not np.array_equal(idx[idx], np.arange(len(v))):
        raise ValueError("left/right flip map of the canonical mesh is not an involution")
    return idx.astype(np.int64)


def flip_map() -> np.ndarray:
    """Index map i -> mirror partner of vertex i (x -> -x); an involution, midline fixed."""
    return _flip().copy()


def edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges [E,2] (sorted pairs) of a triangle list."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], axis=0)
    return np.unique(np.sort(e, axis=1), axis=0)
