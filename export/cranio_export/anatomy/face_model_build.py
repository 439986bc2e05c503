"""Build the FLAME-style face model from the paired reference population.

    python -m cranio_export.anatomy.face_model_build --anatomy build/anatomy --out build/anatomy/face_model.npz

Inputs (written by the skull-anatomy build): ``population.npz`` (face_vertices [S,468,3] mm head
frame, neutral and jaw closed; split 0 train / 1 val / 2 test; ...) and ``template.npz``
(landmark_names / landmark_ids on the skull template, incl. condylion_l / condylion_r).

Identity: PCA of the training faces in the head frame (not Procrustes-aligned: where the face sits
relative to the porions is part of identity and carries skull information); K = the fewest
components that explain >= `variance` of the training variance; basis vectors scaled by their SD so
shape coefficients are ~N(0,1). Jaw: hinge through the mean condylia (+x axis), harmonic jaw weight
field. Expression: designed blendshapes (expressions.py) with their identity-space part removed.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from . import canonical_face as cf
from . import expressions as ex

TRAIN, VAL, TEST = 0, 1, 2


def pca(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x [S,D] -> (mean [D], orthonormal components [R,D], variances [R]) with R = min(S-1, D)."""
    mean = x.mean(0)
    u, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    var = s ** 2 / max(len(x) - 1, 1)
    r = min(len(x) - 1, x.shape[1])
    return mean, vt[:r], var[:r]


def choose_k(var: np.ndarray, variance: float, max_k: int | None = None) -> int:
    ratio = np.cumsum(var) / var.sum()
    k = int(np.searchsorted(ratio, variance - 1e-12) + 1)
    return min(k, max_k or k, len(var))


def jaw_hinge_from_condylia(cond_l: np.ndarray, cond_r: np.ndarray) -> np.ndarray:
    """[2,3]: hinge point = midpoint of the condylia (mm), axis = +x (the head frame's left)."""
    point = 0.5 * (np.asarray(cond_l, np.float64) + np.asarray(cond_r, np.float64))
    return np.stack([point, np.array([1.0, 0.0, 0.0])]).astype(np.float32)


def orthogonalise(expr: np.ndarray, components: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove from each expression [E,V,3] its projection on the identity components [K,V*3];
    returns (expressions, retained norm fraction per expression)."""
    e = expr.reshape(len(expr), -1)
    e2 = e - (e @ components.T) @ components
    retained = np.linalg.norm(e2, axis=1) / np.maximum(np.linalg.norm(e, axis=1), 1e-12)
    return e2.reshape(expr.shape), retained


def build_face_model_arrays(face_vertices: np.ndarray, split: np.ndarray, jaw_hinge: np.ndarray,
                            variance: float = 0.98, max_k: int | None = 100) -> dict[str, np.ndarray]:
    """Face model arrays from a population of neutral faces [S,468,3] (mm, head frame)."""
    fv = np.asarray(face_vertices, np.float64)
    split = np.asarray(split)
    if fv.ndim != 3 or fv.shape[1:] != (cf.NUM_VERTICES, 3):
        raise ValueError(f"face_vertices must be [S,468,3], got {fv.shape}")
    if split.shape != (len(fv),):
        raise ValueError(f"split must be [S]={len(fv)}, got {split.shape}")
    if not np.isfinite(fv).all():
        raise ValueError("face_vertices contains NaN or inf")
    train = fv[split == TRAIN]
    if len(train) < 10:
        raise ValueError(f"need at least 10 training faces, got {len(train)}")
    _, faces = cf.load_canonical()
    flip = cf.flip_map()

    mean_flat, comps, var = pca(train.reshape(len(train), -1))
    k = choose_k(var, variance, max_k)
    sd = np.sqrt(var[:k])
    comps_k = comps[:k]
    mean = mean_flat.reshape(-1, 3)
    # Sign convention (PCA signs are arbitrary): the largest-magnitude entry of each component > 0.
    sign = np.sign(comps_k[np.arange(k), np.abs(comps_k).argmax(1)])
    comps_k = comps_k * sign[:, None]
    shape_basis = (comps_k * sd[:, None]).reshape(k, -1, 3)
    subject_shape = ((fv.reshape(len(fv), -1) - mean_flat) @ comps_k.T) / sd

    names, expr = ex.expression_displacements(mean, faces, flip)
    expr, retained = orthogonalise(expr, comps_k)
    weights = ex.jaw_weights(mean, faces)

    return {
        "mean": mean.astype(np.float32),
        "shape_basis": shape_basis.astype(np.float32),
        "shape_sd": sd.astype(np.float32),
        "expression_basis": expr.astype(np.float32),
        "expression_names": np.array(names),
        "expression_retained": retained.astype(np.float32),
        "jaw_weights": weights,
        "jaw_hinge": np.asarray(jaw_hinge, np.float32),
        "faces": faces.astype(np.int32),
        "flip": flip.astype(np.int32),
        "K": np.int32(k),
        "E": np.int32(len(names)),
        "explained_variance": var.astype(np.float64),
        "subject_shape": subject_shape.astype(np.float32),
        "split": split.astype(np.int8),
        "variance_target": np.float64(variance),
    }


def _landmark(template: dict, name: str) -> int:
    """Vertex id of a named template landmark (names compared case-insensitively: condylion_L)."""
    names = [str(n).lower() for n in template["landmark_names"]]
    if name.lower() not in names:
        raise KeyError(f"template.npz: landmark {name!r} missing (have {sorted(names)})")
    return int(template["landmark_ids"][names.index(name.lower())])


def build_face_model(anatomy_dir: str | Path, out_npz: str | Path, variance: float = 0.98) -> dict:
    anatomy_dir = Path(anatomy_dir)
    pop_path, tpl_path = anatomy_dir / "population.npz", anatomy_dir / "template.npz"
    for p in (pop_path, tpl_path):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: not found (build the reference anatomy first)")
    with np.load(pop_path, allow_pickle=False) as z:
        for key in ("face_vertices", "split"):
            if key not in z.files:
                raise KeyError(f"{pop_path}: missing array {key!r}")
        pop = {k: z[k] for k in z.files}
    with np.load(tpl_path, allow_pickle=False) as z:
        tpl = {k: z[k] for k in z.files}
    il, ir = _landmark(tpl, "condylion_l"), _landmark(tpl, "condylion_r")
    # Hinge at the training population's mean condylia when the population carries skulls in
    # template topology (that is the mean skull the skull decoder rotates), else the template's.
    if "skull_vertices" in pop and pop["skull_vertices"].shape[1] == len(tpl["vertices"]):
        sk = pop["skull_vertices"][pop["split"] == TRAIN]
        hinge = jaw_hinge_from_condylia(sk[:, il].mean(0), sk[:, ir].mean(0))
        hinge_source = "population_mean_condylia"
    else:
        hinge = jaw_hinge_from_condylia(tpl["vertices"][il], tpl["vertices"][ir])
        hinge_source = "template_condylia"
    arrays = build_face_model_arrays(pop["face_vertices"], pop["split"], hinge, variance)
    arrays["jaw_hinge_source"] = np.array(hinge_source)
    arrays["template_jaw_hinge"] = jaw_hinge_from_condylia(tpl["vertices"][il], tpl["vertices"][ir])
    out_npz = Path(out_npz)
    out_npz.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out_npz, **arrays)
    return arrays


def variance_table(var: np.ndarray, ks=(1, 2, 5, 10, 15, 20, 30, 40, 50, 60, 80, 100)) -> list[tuple[int, float]]:
    ratio = np.cumsum(var) / var.sum()
    return [(k, float(ratio[k - 1])) for k in ks if k <= len(var)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--anatomy", default="build/anatomy", help="directory with population.npz, template.npz")
    ap.add_argument("--out", default="build/anatomy/face_model.npz")
    ap.add_argument("--variance", type=float, default=0.98, help="explained-variance target for K")
    a = ap.parse_args(argv)
    arr = build_face_model(a.anatomy, a.out, a.variance)
    print(f"wrote {a.out}: K={int(arr['K'])} E={int(arr['E'])} hinge=({', '.join(f'{x:.2f}' for x in arr['jaw_hinge'][0])}) "
          f"({arr['jaw_hinge_source']})")
    print("K  explained variance (train)")
    for k, r in variance_table(arr["explained_variance"]):
        print(f"{k:3d}  {100 * r:.2f}%")
    for n, r in zip(arr["expression_names"], arr["expression_retained"]):
        print(f"expression {n}: {100 * r:.1f}% of its norm kept after removing the identity part")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
