"""Build a skull PCA model from your own CT-derived skull meshes.

    python -m cranio_export.registration.skull_model --template build/anatomy/template.npz \
        --out my_skull_model.npz skull_001.stl skull_002.ply ...

Each mesh (any topology, any placement, mm) is registered to the template: rigid ICP (global
search, no scale: CT is metric), then optimal-step NICP of the template onto it. The registered
template vertices are brought back into the template's head frame with the inverse rigid map, so
every subject has the template's vertex order in one frame; then PCA (mean, basis scaled by SD,
closed-form coefficients), the same layout as the reference skull model.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from . import register


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: mesh file not found")
    try:
        m = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise ValueError(f"{path}: cannot read mesh ({exc})") from exc
    if len(m.vertices) < 4 or len(m.faces) < 1:
        raise ValueError(f"{path}: empty mesh")
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def register_to_template(template_vertices, template_faces, vertices, faces, **kw) -> dict:
    """Template topology on one mesh: dict(vertices [N,3] in the template frame, rigid, distance)."""
    rig, res = register(template_vertices, template_faces, vertices, faces, **kw)
    return {"vertices": rig.inverse_apply(res.vertices), "rotation": rig.rotation,
            "translation": rig.translation, "distance": res.distance}


def pca_model(samples: np.ndarray, n_components: int) -> dict:
    """samples [S,N,3] -> mean [N,3], basis [C,N,3] (unit-variance coefficients), sd [C], coeffs [S,C]."""
    s = samples.reshape(len(samples), -1)
    mean = s.mean(0)
    u, sv, vt = np.linalg.svd(s - mean, full_matrices=False)
    c = min(n_components, len(samples) - 1)
    if c < 1:
        raise ValueError("need at least 2 meshes for a PCA model")
    sd = sv[:c] / np.sqrt(max(len(samples) - 1, 1))
    comps = vt[:c]
    coeffs = ((s - mean) @ comps.T) / sd
    var = sv ** 2 / max(len(samples) - 1, 1)
    return {"mean": mean.reshape(-1, 3), "basis": (comps * sd[:, None]).reshape(c, -1, 3), "sd": sd,
            "coeffs": coeffs, "explained_variance_ratio": np.cumsum(var)[:c] / var.sum()}


def build_skull_model_from_meshes(paths, template_npz, out_npz=None, n_components: int = 50, **kw) -> dict:
    """Register every mesh in `paths` to the template in `template_npz`, then PCA. Keyword
    arguments go to nicp (e.g. stiffness). Returns (and optionally saves) the model arrays plus
    per-mesh registration distances."""
    tz = Path(template_npz)
    if not tz.is_file():
        raise FileNotFoundError(f"{tz}: template not found")
    with np.load(tz, allow_pickle=False) as z:
        tv, tf = z["vertices"].astype(np.float64), z["faces"].astype(np.int64)
        parts = z["parts"] if "parts" in z.files else np.zeros(len(tv), np.uint8)
    regs, dists = [], []
    for p in paths:
        v, f = load_mesh(p)
        r = register_to_template(tv, tf, v, f, **kw)
        regs.append(r["vertices"])
        dists.append([float(r["distance"].mean()), float(np.percentile(r["distance"], 95))])
    model = pca_model(np.stack(regs), n_components)
    model |= {"faces": tf.astype(np.int32), "parts": parts, "registration_mm": np.array(dists),
              "sources": np.array([str(p) for p in paths])}
    if out_npz:
        Path(out_npz).parent.mkdir(parents=True, exist_ok=True)
        np.savez(out_npz, **{k: (np.asarray(v, np.float32) if np.asarray(v).dtype == np.float64 else v)
                             for k, v in model.items()})
    return model


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Build a skull PCA model from CT skull meshes")
    ap.add_argument("meshes", nargs="+", help="skull meshes (.stl/.ply/.obj, mm)")
    ap.add_argument("--template", default="build/anatomy/template.npz")
    ap.add_argument("--out", required=True)
    ap.add_argument("--components", type=int, default=50)
    a = ap.parse_args(argv)
    m = build_skull_model_from_meshes(a.meshes, a.template, a.out, a.components)
    for src, (mean, p95) in zip(m["sources"], m["registration_mm"]):
        print(f"{src}: registration distance mean {mean:.3f} mm, p95 {p95:.3f} mm")
    print(f"wrote {a.out}: {m['basis'].shape[0]} components")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
