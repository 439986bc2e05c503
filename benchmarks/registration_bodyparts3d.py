"""Register the skull template's parts onto the original BodyParts3D meshes (a different topology with
CT-like hygiene: raw STL triangle soups, overlapping bone shells with their inner surfaces), at random
rigid placements, and record time, surface distance, correspondence error and the per-stage NICP log
in the "BodyParts3D targets" section of benchmarks/results/registration.md.

    python benchmarks/registration_bodyparts3d.py [--template build/anatomy/template.npz] [--parts mandible cranium]

Truth: the template was made from these bones (docs/anatomy.md), so each template vertex's own
position, mapped from the head frame back to the bones' frame (the rigid map between the template's
recorded landmark rule points and the same rules located again on the bones) and carried by the
placement, is its corresponding point (up to the template's ~0.3 mm distance from the bone). Also measures the fill-in of one NICP factorisation under scipy's default
COLAMD ordering and the minimum-degree ordering NICP uses.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO / "sdk"), str(REPO / "export")]

from cranio.scan_fit import rotation_matrix  # noqa: E402
from cranio_export.anatomy.sources import bodyparts3d_parts, shared_data_dir  # noqa: E402
from cranio_export.anatomy.template import PART_ID, body_to_provisional, load_template  # noqa: E402
from cranio_export.registration import register  # noqa: E402

BEGIN, END = "<!-- bodyparts3d:begin -->", "<!-- bodyparts3d:end -->"


def _soup(group: str):
    """The raw STL triangles of every bone of a group, unwelded (as a CT export might give them)."""
    import trimesh

    vs, fs, off = [], [], 0
    for p in bodyparts3d_parts():
        if p["group"] != group:
            continue
        tm = trimesh.load(shared_data_dir() / "bodyparts3d" / f"FMA{p['fma_number']}.stl", process=False, force="mesh")
        vs.append(body_to_provisional(tm.vertices))
        fs.append(np.asarray(tm.faces, np.int64) + off)
        off += len(tm.vertices)
    return np.concatenate(vs), np.concatenate(fs)


def _warp(v, amp, sigma, rng, n=6):
    cen = v[rng.choice(len(v), n, replace=False)]
    dirs = rng.normal(0, amp, (n, 3))
    return lambda x: x + np.exp(-((x[:, None] - cen[None]) ** 2).sum(-1) / (2 * sigma ** 2)) @ dirs


def _fill(tv, tf):
    """Fill-in (L+U non-zeros) of the first NICP system at alpha = 50, COLAMD vs minimum degree."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    from cranio_export.registration.nicp import _edges

    v = (tv - tv.mean(0)) / np.sqrt(((tv - tv.mean(0)) ** 2).sum(1).mean())
    n, e = len(v), _edges(tf)
    m = len(e)
    inc = sp.coo_matrix((np.r_[np.ones(m), -np.ones(m)], (np.r_[np.arange(m), np.arange(m)], np.r_[e[:, 0], e[:, 1]])),
                        shape=(m, n))
    mg = sp.kron(inc, sp.eye(4)).tocsr()
    d = sp.csr_matrix((np.c_[v, np.ones(n)].ravel(), (np.repeat(np.arange(n), 4), np.arange(4 * n))), shape=(n, 4 * n))
    a = (50.0 ** 2 * (mg.T @ mg) + d.T @ d + 1e-10 * sp.identity(4 * n)).tocsc()
    out = {}
    for name, kw in (("COLAMD", {"permc_spec": "COLAMD"}),
                     ("MMD_AT_PLUS_A", {"permc_spec": "MMD_AT_PLUS_A", "diag_pivot_thresh": 0.0,
                                        "options": {"SymmetricMode": True}})):
        t = time.perf_counter()
        lu = splu(a, **kw)
        out[name] = (int(lu.L.nnz + lu.U.nnz), time.perf_counter() - t)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--template", type=Path, default=REPO / "build" / "anatomy" / "template.npz")
    ap.add_argument("--parts", nargs="+", default=["mandible", "cranium"])
    ap.add_argument("--placements", type=int, default=1)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "registration.md")
    a = ap.parse_args(argv)
    tpl = load_template(a.template)
    from cranio.scan_fit import similarity_procrustes
    from cranio_export.anatomy.landmarks import locate_landmarks
    from cranio_export.anatomy.template import load_bones

    rule = locate_landmarks(load_bones())                       # bones' (provisional) frame
    names = [str(n) for n in tpl.landmark_names if str(n) in rule]
    head = np.stack([tpl.landmark_points[list(tpl.landmark_names).index(n)] for n in names]).astype(np.float64)
    _, r_hp, t_hp = similarity_procrustes(head, np.stack([rule[n] for n in names]), np.ones(len(names)), False)
    frame_err = np.linalg.norm(head @ r_hp.T + t_hp - np.stack([rule[n] for n in names]), axis=1).max()
    print(f"head -> bones frame: max landmark residual {frame_err:.2e} mm")
    rng = np.random.default_rng(0)
    rows, stages, fills = [], [], []
    for part in a.parts:
        sel = tpl.faces[tpl.parts[tpl.faces[:, 0]] == PART_ID[part]].astype(np.int64)
        used = np.unique(sel)
        remap = np.full(len(tpl.vertices), -1, np.int64)
        remap[used] = np.arange(len(used))
        # the template is in the head frame, the bones in their own: the registration finds the pose
        tv, tf = tpl.vertices[used].astype(np.float64), remap[sel]
        gv, gf = _soup(part)
        fills.append((part, len(tv), _fill(tv, tf)))
        for warped in [flag for _ in range(a.placements) for flag in (False, True)]:
            r, t = rotation_matrix(rng.normal(size=3) * 2.0), rng.uniform(-300, 300, 3)
            truth = tv @ r_hp.T + t_hp
            # warped: smooth Gaussian bumps (6 centres, 3 mm amplitude, sigma 25 mm) applied to both the
            # bones and the truth, so NICP has a real deformation to recover
            w = _warp(truth, 3.0, 25.0, rng) if warped else (lambda x: x)
            t0 = time.perf_counter()
            rig, res = register(tv, tf, w(gv) @ r.T + t, gf)
            dt = time.perf_counter() - t0
            back = (res.vertices - t) @ r                      # undo the placement
            truth = w(truth)
            corr = np.linalg.norm(back - truth, axis=1)
            rig_back = (rig.apply(tv) - t) @ r
            rigid_corr = np.linalg.norm(rig_back - truth, axis=1)
            rows.append((part + (" (warped)" if warped else ""), len(tv), len(gv), len(gf), rig.iterations, rig.rms, rigid_corr.mean(),
                         corr.mean(), np.percentile(corr, 95), res.distance.mean(), np.percentile(res.distance, 95), dt))
            stages.append((rows[-1][0], res.iterations))
            print(rows[-1], flush=True)
    cpu = platform.processor() or platform.machine()
    load = os.getloadavg()[0]
    lines = [BEGIN, "", "## BodyParts3D targets (template parts -> original bone meshes)", "",
             f"Regenerate: `python benchmarks/registration_bodyparts3d.py`. Machine: {os.cpu_count()} cores ({cpu}), "
             f"shared with other work (load average {load:.1f} at the end of the run), so times are upper bounds.",
             "Target: the raw STL triangles of every bone of the part (unwelded, the cranium's 21 overlapping bones "
             "with their inner surfaces), at a random rigid placement; `register` welds and cleans it first. "
             "Correspondence: distance of each registered template vertex to its own position in the bones' frame "
             "(the template was built from these bones, so any motion away from it is error). Warped rows: the same "
             "smooth 3 mm Gaussian-bump warp applied to bones and truth. The table above this section comes from "
             "`cranio_export.registration.benchmark` on the clean template and its rebuilt population, "
             "with the same NICP as here.", "",
             "| part | template V | target V / F | rigid iterations | rigid RMS (mm) | rigid corr. mean | NICP corr. mean | "
             "NICP corr. p95 | surface mean | surface p95 | time (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for p, nt, ng, nf, it, rms, rc, c, c95, s, s95, dt in rows:
        lines.append(f"| {p} | {nt} | {ng} / {nf} | {it} | {rms:.2f} | {rc:.2f} | {c:.2f} | {c95:.2f} | {s:.3f} | {s95:.3f} | {dt:.1f} |")
    lines += ["", "NICP per stage (alpha, inner iterations, step criterion met, RMS residual of kept pairs mm, "
              "kept share, L+U non-zeros, seconds):", ""]
    for p, log in stages:
        lines.append(f"- {p}: " + "; ".join(
            f"{s['alpha']:g}: {s['iterations']}{'' if s['converged'] else ' (max)'}, {s['rms_residual']:.3f}, "
            f"{s['kept']:.2f}, {s['fill_nnz'] / 1e6:.2f} M, {s['seconds']:.1f} s" for s in log))
    lines += ["", "Fill-in of one factorisation (alpha 50, the template part's own system):", "",
              "| part | unknowns | COLAMD (scipy default) L+U nnz / s | minimum degree on A+A^T (NICP) L+U nnz / s |",
              "|---|---|---|---|"]
    for p, nt, fl in fills:
        lines.append(f"| {p} | {4 * nt} | {fl['COLAMD'][0] / 1e6:.2f} M / {fl['COLAMD'][1]:.1f} | "
                     f"{fl['MMD_AT_PLUS_A'][0] / 1e6:.2f} M / {fl['MMD_AT_PLUS_A'][1]:.1f} |")
    lines += ["", END]
    text = a.out.read_text() if a.out.is_file() else ""
    if BEGIN in text:
        text = text[:text.index(BEGIN)] + "\n".join(lines) + text[text.index(END) + len(END):]
    else:
        text = text.rstrip("\n") + "\n\n" + "\n".join(lines) + "\n"
    a.out.write_text(text)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
