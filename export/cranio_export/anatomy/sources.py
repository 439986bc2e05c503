"""Where the reference data live and how to read them.

The reference inputs (BodyParts3D skull, Howells/DCP craniometrics, soft-tissue thickness tables)
sit beside the repository in ``../shared/data`` (override with the environment variable
``CRANIO_SHARED_DATA``). They are read, never copied into the repository.
"""
from __future__ import annotations

import csv
import json
import os
from functools import lru_cache
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[3]

BODYPARTS3D_CREDIT = ("BodyParts3D, \u00a9 The Database Center for Life Science licensed under "
                      "CC Attribution-Share Alike 2.1 Japan")
BODYPARTS3D_LICENSE = "CC BY-SA 2.1 JP"


def shared_data_dir() -> Path:
    env = os.environ.get("CRANIO_SHARED_DATA")
    d = Path(env) if env else REPO_ROOT.parent / "shared" / "data"
    if not (d / "bodyparts3d" / "parts.json").is_file():
        raise FileNotFoundError(f"{d}: reference data not found (expected bodyparts3d/parts.json); "
                                "set CRANIO_SHARED_DATA to the shared data folder")
    return d


@lru_cache(maxsize=1)
def bodyparts3d_parts() -> list[dict]:
    with open(shared_data_dir() / "bodyparts3d" / "parts.json") as fh:
        return json.load(fh)["parts"]


def bodyparts3d_mesh(fma_number: int):
    """(vertices float64 [n,3], faces int64 [m,3]) of one BodyParts3D part, welded, in its own frame."""
    import trimesh

    path = shared_data_dir() / "bodyparts3d" / f"FMA{fma_number}.stl"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: BodyParts3D part missing")
    tm = trimesh.load(path, process=True, force="mesh")
    if len(tm.faces) == 0:
        raise ValueError(f"{path}: no triangles")
    return np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64)


@lru_cache(maxsize=1)
def howells_summary() -> dict:
    with open(shared_data_dir() / "craniometrics" / "summary.json") as fh:
        return json.load(fh)


@lru_cache(maxsize=1)
def dcp_mandible() -> dict:
    with open(shared_data_dir() / "craniometrics" / "mandible.json") as fh:
        return json.load(fh)


@lru_cache(maxsize=1)
def fstt_rows() -> list[dict]:
    """Soft-tissue thickness table rows (landmark_code, mean_mm, sd_mm, ...)."""
    with open(shared_data_dir() / "soft_tissue" / "fstt.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        r["mean_mm"] = float(r["mean_mm"])
        r["sd_mm"] = float(r["sd_mm"])
    return rows
