"""Build the reference anatomy: template -> population -> skull PCA, each step cached.

    python -m cranio_export.anatomy.build --out build/anatomy [--subjects 2000] [--seed 0] [--force]

Each step writes one .npz into --out and is skipped when that file exists and its recorded inputs
(source file hashes, parameters, code version) match; --force rebuilds everything.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from .sources import shared_data_dir

STEP_VERSION = {"template": 4, "population": 1, "skull_pca": 1}


def _source_digest(*rel: str) -> str:
    h = hashlib.sha256()
    root = shared_data_dir()
    for r in rel:
        for p in sorted((root / r).glob("*")) if (root / r).is_dir() else [root / r]:
            if p.is_file():
                h.update(p.name.encode())
                h.update(str(p.stat().st_size).encode())
    return h.hexdigest()[:16]


def _code_digest(*modules: str) -> str:
    h = hashlib.sha256()
    here = Path(__file__).parent
    for m in modules:
        h.update((here / f"{m}.py").read_bytes())
    return h.hexdigest()[:16]


def _cached(path: Path, key: dict, force: bool) -> bool:
    meta = path.with_suffix(".json")
    if force or not path.is_file() or not meta.is_file():
        return False
    try:
        return json.loads(meta.read_text()).get("key") == key
    except (OSError, ValueError):
        return False


def _write_meta(path: Path, key: dict, info: dict) -> None:
    path.with_suffix(".json").write_text(json.dumps({"key": key, **info}, indent=1))


def build_template_step(out: Path, force: bool = False) -> Path:
    from . import template as template_mod
    from .template import build_template

    path = out / "template.npz"
    key = {"version": STEP_VERSION["template"], "sources": _source_digest("bodyparts3d"),
           "code": _code_digest("template", "landmarks")}
    if _cached(path, key, force):
        print(f"template: cached {path}")
        return path
    t = time.time()
    template_mod.UNION_CACHE_DIR = out / "cache"
    tpl = build_template()
    tpl.save(path)
    _write_meta(path, key, {"vertices": int(len(tpl.vertices)), "faces": int(len(tpl.faces)),
                            "landmarks": int(len(tpl.landmark_names)), "seconds": round(time.time() - t, 1)})
    write_landmark_json(tpl, Path(__file__).parent / "data" / "template_landmarks.json")
    print(f"template: {len(tpl.vertices)} vertices, {len(tpl.faces)} faces, "
          f"{len(tpl.landmark_names)} landmarks -> {path} ({time.time() - t:.0f} s)")
    return path


def write_landmark_json(tpl, path: Path) -> None:
    """The template's landmark vertex ids and positions (head frame, mm), committed as package data."""
    from .sources import BODYPARTS3D_CREDIT, BODYPARTS3D_LICENSE
    from .template import PART_NAMES

    doc = {"description": "Craniometric landmarks of the cranio skull template (vertex ids into "
                          "build/anatomy/template.npz vertices; positions in the head frame, mm). Located by "
                          "the geometric rules in cranio_export/anatomy/landmarks.py; see docs/anatomy.md.",
           "head_frame": "origin midpoint of porions; +x subject's left, +y superior, +z anterior; "
                         "Frankfurt plane (porions, left orbitale) y = 0",
           "num_vertices": int(len(tpl.vertices)), "num_faces": int(len(tpl.faces)),
           "license": BODYPARTS3D_LICENSE, "credit": BODYPARTS3D_CREDIT,
           "landmarks": {str(n): {"vertex": int(i), "part": PART_NAMES[int(tpl.parts[i])],
                                  "position_mm": [round(float(c), 3) for c in tpl.vertices[i]]}
                         for n, i in zip(tpl.landmark_names, tpl.landmark_ids)}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n")


def build_population_step(out: Path, n_subjects: int, seed: int, force: bool = False, workers: int = 1) -> Path:
    from .population import generate_population, save_population
    from .template import load_template

    tpath = build_template_step(out, force=False)
    path = out / "population.npz"
    key = {"version": STEP_VERSION["population"], "template": _file_digest(tpath), "subjects": n_subjects,
           "seed": seed, "sources": _source_digest("craniometrics") + _source_digest("soft_tissue"),
           # surface: the skin clearing's closest points (their last bits decide which skin corners a
           # tie pushes, so the faces move by millimetres with them: tests/test_face_model_repro.py)
           "code": _code_digest("population", "craniometrics", "skin", "surface")}
    if _cached(path, key, force):
        print(f"population: cached {path}")
        return path
    t = time.time()
    # finished chunks are kept under cache/ by this step's key: an interrupted build resumes
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    pop = generate_population(load_template(tpath), n_subjects, seed, progress=True, workers=workers,
                              chunk_cache=out / "cache", cache_key=digest)
    save_population(path, pop)
    _write_meta(path, key, {"subjects": n_subjects, "seconds": round(time.time() - t, 1)})
    print(f"population: {n_subjects} subjects -> {path} ({time.time() - t:.0f} s)")
    return path


def build_skull_pca_step(out: Path, n_subjects: int, seed: int, force: bool = False, workers: int = 1) -> Path:
    from .skull_pca import fit_skull_pca

    ppath = build_population_step(out, n_subjects, seed, force=False, workers=workers)
    path = out / "skull_pca.npz"
    key = {"version": STEP_VERSION["skull_pca"], "population": _file_digest(ppath),
           "code": _code_digest("skull_pca")}
    if _cached(path, key, force):
        print(f"skull_pca: cached {path}")
        return path
    t = time.time()
    z = np.load(ppath)
    pca = fit_skull_pca(z["skull_vertices"][z["split"] == 0])
    pca.save(path)
    _write_meta(path, key, {"seconds": round(time.time() - t, 1)})
    print(f"skull_pca: -> {path} ({time.time() - t:.0f} s)")
    return path


def _file_digest(p: Path) -> str:
    """Digest of an .npz's array contents (not its zip bytes, which carry timestamps)."""
    h = hashlib.sha256()
    with np.load(p, allow_pickle=False) as z:
        for k in sorted(z.files):
            a = z[k]
            h.update(k.encode())
            h.update(str(a.dtype).encode() + str(a.shape).encode())
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("build/anatomy"))
    ap.add_argument("--subjects", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--step", choices=["template", "population", "skull_pca", "all"], default="all")
    ap.add_argument("--force", action="store_true", help="rebuild the chosen step even if cached")
    ap.add_argument("--workers", type=int, default=1, help="processes for the population (same result)")
    a = ap.parse_args(argv)
    if a.subjects < 10:
        ap.error("--subjects must be at least 10 (train/val/test splits)")
    a.out.mkdir(parents=True, exist_ok=True)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    if a.step == "template":
        build_template_step(a.out, a.force)
    elif a.step == "population":
        build_population_step(a.out, a.subjects, a.seed, a.force, a.workers)
    else:
        build_skull_pca_step(a.out, a.subjects, a.seed, a.force, a.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
