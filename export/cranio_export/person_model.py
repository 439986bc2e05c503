"""The multi-view error model of sdk/cranio/person.py as bundle arrays (issue #15 item 3).

``benchmarks/multiview_eval.py --write-model`` measures it for one face_fit and writes
sdk/cranio/person_data/<face_fit sha256[:16]>.npz; the bundle carries it as raw float32 arrays (C++ reads
no npz) plus a ``person_model`` manifest entry with the scalars. The npz is taken, not recomputed (the
measurement fits 1,500 synthetic photos: minutes); when a bundle's face_fit has none (a retrained or
re-exported face_fit), ``measure`` runs that measurement on the written bundle (about 3 min on 2 cores)
and the bundle is written again with it; without the anatomy build it gets no model (logged).
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
DATA_DIR = REPO / "sdk" / "cranio" / "person_data"
#: bundle array key -> npz key
ARRAYS = {"person_cov_ind": "cov_ind", "person_yaw_edges": "yaw_edges", "person_cov_sys": "cov_sys",
          "person_fit_sd_ratio": "fit_sd_ratio"}
VERSION = 1


def person_model(face_fit: Path, log=print) -> tuple[dict, dict]:
    """(arrays, manifest extra) of the error model measured for this face_fit file; ({}, {}) when none."""
    sha = hashlib.sha256(Path(face_fit).read_bytes()).hexdigest()
    src = DATA_DIR / f"{sha[:16]}.npz"
    if not src.is_file():
        log(f"[person] no multi-view error model measured for {face_fit} (sha256 {sha[:16]}) in {DATA_DIR}")
        return {}, {}
    with np.load(src, allow_pickle=False) as z:
        if int(z["version"]) != VERSION or str(z["face_fit_sha256"]) != sha:
            raise RuntimeError(f"{src}: version {int(z['version'])} / face_fit {str(z['face_fit_sha256'])[:16]} "
                               f"does not match version {VERSION} / {sha[:16]}")
        arrays = {k: np.ascontiguousarray(z[n], np.float32) for k, n in ARRAYS.items()}
        entry = {"version": VERSION, "d2_threshold": float(z["d2_threshold"]), "d2_quantile": float(z["d2_quantile"]),
                 "arrays": list(ARRAYS), "face_fit_sha256": sha,
                 "fitted_on": "validation split (benchmarks/multiview_eval.py --write-model)"}
    b, k = arrays["person_cov_ind"].shape[0], arrays["person_cov_sys"].shape[0]
    if arrays["person_cov_ind"].shape != (b, k, k) or arrays["person_yaw_edges"].shape != (b - 1,):
        raise RuntimeError(f"{src}: cov_ind {arrays['person_cov_ind'].shape} / yaw_edges "
                           f"{arrays['person_yaw_edges'].shape} / cov_sys {arrays['person_cov_sys'].shape} disagree")
    log(f"[person] multi-view error model from {src.relative_to(REPO)}")
    return arrays, {"person_model": entry}


def with_person_model(arrays: dict, extra: dict, face_fit: Path | None, log=print) -> tuple[dict, dict]:
    """``arrays`` / ``extra`` with any person model replaced by the one of ``face_fit`` (a base bundle's
    model belongs to the base's face_fit; the mobile face_fit has its own)."""
    arrays = {k: v for k, v in arrays.items() if k not in ARRAYS}
    extra = {k: v for k, v in (extra or {}).items() if k != "person_model"}
    if face_fit is not None:
        pa, pe = person_model(face_fit, log)
        arrays.update(pa)
        extra.update(pe)
    return arrays, extra


def measure(bundle_dir: Path, anatomy: Path, report: Path, log=print) -> bool:
    """``benchmarks/multiview_eval.py --write-model`` on a written bundle whose face_fit has no npz yet:
    writes sdk/cranio/person_data/<sha16>.npz (commit it with the bundle) and its table to ``report``.
    False (logged, the bundle keeps no model) when the anatomy build or the script is missing or it fails."""
    script = REPO / "benchmarks" / "multiview_eval.py"
    if not script.is_file() or not (Path(anatomy) / "population.npz").is_file():
        log(f"[person] {anatomy}: no anatomy build to measure the multi-view error model on; the bundle has none")
        return False
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "sdk"), str(REPO / "export"), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, str(script), "--write-model", "--bundle", str(bundle_dir), "--anatomy", str(anatomy),
           "--out", str(report)]
    log("[person] measuring the multi-view error model: $ " + " ".join(cmd))
    r = subprocess.run(cmd, cwd=REPO, env=env)
    if r.returncode != 0:
        log(f"[person] multiview_eval failed (exit {r.returncode}); the bundle has no multi-view error model")
        return False
    return True
