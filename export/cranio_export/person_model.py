"""The multi-view error model of sdk/cranio/person.py as bundle arrays (issue #15 item 3).

``benchmarks/multiview_eval.py --write-model`` measures it for one face_fit and writes
sdk/cranio/person_data/<face_fit sha256[:16]>.npz; the bundle carries it as raw float32 arrays (C++ reads
no npz) plus a ``person_model`` manifest entry with the scalars. The npz is taken, not recomputed (the
measurement fits 1,500 synthetic photos: minutes); when a bundle's face_fit has none (a retrained or
re-exported face_fit), ``measure`` runs that measurement (cranio_export.person_eval.write_model) on the
written bundle and the bundle is written again with it; without the anatomy build it gets no model (logged).
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
DATA_DIR = REPO / "sdk" / "cranio" / "person_data"
#: bundle array key -> npz key
ARRAYS = {"person_cov_ind": "cov_ind", "person_yaw_edges": "yaw_edges", "person_cov_sys": "cov_sys",
          "person_fit_sd_ratio": "fit_sd_ratio"}
VERSION = 1
JOINT_ARRAY = "person_joint_fit_sd_ratio"  # optional: the joint fit's sd_fit ratio (cranio.joint_fit.JOINT_ARRAY)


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
        if "joint_fit_sd_ratio" in z.files:  # models measured since the joint fit (cranio.joint_fit.JOINT_ARRAY)
            arrays[JOINT_ARRAY] = np.ascontiguousarray(z["joint_fit_sd_ratio"], np.float32)
        entry = {"version": VERSION, "d2_threshold": float(z["d2_threshold"]), "d2_quantile": float(z["d2_quantile"]),
                 "arrays": list(arrays), "face_fit_sha256": sha,
                 "fitted_on": "validation split (benchmarks/multiview_eval.py --write-model)"}
        if "d2_source" in z.files:  # a threshold raised by what real photos need (benchmarks/person_real_views.py)
            entry["d2_threshold_source"] = str(z["d2_source"])
    b, k = arrays["person_cov_ind"].shape[0], arrays["person_cov_sys"].shape[0]
    if arrays["person_cov_ind"].shape != (b, k, k) or arrays["person_yaw_edges"].shape != (b - 1,):
        raise RuntimeError(f"{src}: cov_ind {arrays['person_cov_ind'].shape} / yaw_edges "
                           f"{arrays['person_yaw_edges'].shape} / cov_sys {arrays['person_cov_sys'].shape} disagree")
    log(f"[person] multi-view error model from {src.relative_to(REPO)}")
    return arrays, {"person_model": entry}


def with_person_model(arrays: dict, extra: dict, face_fit: Path | None, log=print) -> tuple[dict, dict]:
    """``arrays`` / ``extra`` with any person model replaced by the one of ``face_fit`` (a base bundle's
    model belongs to the base's face_fit; the mobile face_fit has its own)."""
    arrays = {k: v for k, v in arrays.items() if k not in ARRAYS and k != JOINT_ARRAY}
    extra = {k: v for k, v in (extra or {}).items() if k != "person_model"}
    if face_fit is not None:
        pa, pe = person_model(face_fit, log)
        arrays.update(pa)
        extra.update(pe)
    return arrays, extra


def measure(bundle_dir: Path, anatomy: Path, report: Path, log=print) -> bool:
    """Measure the multi-view error model of a written bundle whose face_fit has no npz yet
    (cranio_export.person_eval.write_model, the code benchmarks/multiview_eval.py --write-model runs):
    writes sdk/cranio/person_data/<sha16>.npz (commit it with the bundle) and a one-line summary to
    ``report`` (the full table: benchmarks/multiview_eval.py). False (logged, the bundle keeps no model)
    when the anatomy build is missing or the measurement fails."""
    if not (Path(anatomy) / "population.npz").is_file():
        log(f"[person] {anatomy}: no anatomy build to measure the multi-view error model on; the bundle has none")
        return False
    from .person_eval import write_model
    from .skull.uncertainty import open_chain

    log(f"[person] measuring the multi-view error model of {bundle_dir} on {anatomy} (validation split)")
    try:
        ch = open_chain(Path(anatomy), Path(anatomy) / "face_model.npz", Path(bundle_dir))
        lines = []
        path = write_model(ch, Path(bundle_dir), log=lambda m: (lines.append(m), log(m)))
    except Exception as e:  # the bundle stays valid without a model; say why
        log(f"[person] measuring the multi-view error model failed ({type(e).__name__}: {e}); the bundle has none")
        return False
    Path(report).parent.mkdir(parents=True, exist_ok=True)
    Path(report).write_text("\n".join(lines + [f"model: {path}", "table: python benchmarks/multiview_eval.py "
                                                f"--bundle {bundle_dir} --anatomy {anatomy}", ""]))
    return True


def alias(old_face_fit: Path, new_face_fit: Path, landmarks: np.ndarray, log=print, data_dir: Path = DATA_DIR,
          max_rel: float = 0.0) -> Path:
    """The measured error model of ``old_face_fit`` written for ``new_face_fit`` (a re-export of the same
    checkpoint, e.g. a leaner graph), refused unless the two graphs' outputs on ``landmarks`` [N,468,3]
    float32 agree: bitwise by default, or within ``max_rel`` of each output's largest magnitude (float32
    rounding of a reordered graph; the error model is a statistic of face_fit's errors, whose SDs are ~1e5
    times larger). Re-measuring instead would not reproduce the shipped model (a fresh write_model moves
    cov_ind by ~0.009) nor its threshold raised for real photos (person_real_views.py). The npz records
    the graph it came from and the largest relative difference."""
    import onnxruntime as ort

    old_sha, new_sha = (hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in (old_face_fit, new_face_fit))
    src, dst = Path(data_dir) / f"{old_sha[:16]}.npz", Path(data_dir) / f"{new_sha[:16]}.npz"
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no error model measured for {old_face_fit}")
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = 1, 1
    runs = []
    for p in (old_face_fit, new_face_fit):
        s = ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"])
        runs.append([s.run(None, {"landmarks": landmarks[i:i + 64]}) for i in range(0, len(landmarks), 64)])
    worst = 0.0
    for k in range(len(runs[0][0])):
        x, y = (np.concatenate([r[k] for r in run]).astype(np.float64) for run in runs)
        if x.shape != y.shape or not np.array_equal(np.isnan(x), np.isnan(y)):
            raise RuntimeError(f"{new_face_fit}: output {k} differs from {old_face_fit}'s in shape or NaNs")
        ok = ~np.isnan(x)
        rel = float(np.abs(x[ok] - y[ok]).max(initial=0.0) / max(float(np.abs(x[ok]).max(initial=0.0)), 1e-30))
        worst = max(worst, rel)
    if worst > max_rel:
        raise RuntimeError(f"{new_face_fit}: outputs differ from {old_face_fit}'s by {worst:.3g} of their magnitude "
                           f"(allowed {max_rel:.3g}); measure its model instead (benchmarks/multiview_eval.py --write-model)")
    with np.load(src, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    data["face_fit_sha256"] = np.asarray(new_sha)
    data["aliased_from"] = np.asarray(old_sha)
    data["aliased_max_rel_diff"] = np.asarray(worst)
    np.savez(dst, **data)
    log(f"[person] {dst}: {src.name}'s model; outputs on {len(landmarks)} landmark sets "
        + ("bitwise equal" if worst == 0 else f"within {worst:.3g} of their magnitude"))
    return dst


def _alias_main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="python -m cranio_export.person_model OLD.onnx NEW.onnx LANDMARKS.npy: "
                                             + (alias.__doc__ or "").split("\n")[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("landmarks", type=Path, help="[N,468,3] float32 landmark sets to compare the graphs on")
    ap.add_argument("--max-rel", type=float, default=0.0,
                    help="largest allowed difference per output, relative to its largest magnitude (default 0: bitwise)")
    a = ap.parse_args(argv)
    alias(a.old, a.new, np.load(a.landmarks).astype(np.float32), max_rel=a.max_rel)
    return 0


if __name__ == "__main__":
    raise SystemExit(_alias_main())
