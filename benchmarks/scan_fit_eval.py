"""Scan fit on test scans built from the project's own face model (benchmarks/scan_fit_scans.py): pose error,
shape error, face vertex error, skull error against the same subject's true skull (the bundle's regressor and
decoder at the true shape and jaw, placed with the true pose), refusal of non-faces, and time per fit.
Writes benchmarks/results/scan_fit.md. Run single-threaded on one core, as the target machine would:

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 taskset -c 0 .venv/bin/python benchmarks/scan_fit_eval.py
"""
from __future__ import annotations

import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
import cranio  # noqa: E402
from cranio import scan_fit as sf  # noqa: E402
from scan_fit_scans import make_scan, non_faces  # noqa: E402

BUNDLE = REPO / "sdk" / "cranio" / "models" / "default"
CASES = [  # (label, kind, vertices, units, point cloud)
    ("whole head, low-poly", "head", 2000, "mm", False),
    ("whole head", "head", 20000, "cm", False),
    ("whole head, dense", "head", 100000, "m", False),
    ("face only, holes", "face", 10000, "mm", False),
    ("face only, point cloud", "face", 8000, "m", True),
]
SEEDS = (1, 2, 3)


def rot_err(a, b):
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def chamfer(a, b):
    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def main():
    pred = cranio.Predictor.from_bundle(str(BUNDLE))
    m = pred._face_model()
    rows = []
    for label, kind, nv, units, cloud in CASES:
        for seed in SEEDS:
            s = make_scan(m, seed, kind, nv, units=units)
            faces = None if cloud else s["faces"]
            t0 = time.process_time()
            r = sf.fit_face_to_scan(s["scan"], faces, m, units="auto")
            dt = time.process_time() - t0
            mm = s["mm"]
            face_err = np.linalg.norm(r["vertices"] - s["truth"], axis=1) * mm
            shape = np.asarray(r["shape"], np.float32)[None]
            sk = pred.skull_decoder.run(pred.skull_regressor.run(shape, 0.5), np.float32([[r["jaw"][0]]]), shape)[0]
            ts = np.float32(s["shape"])[None]
            sk_t = pred.skull_decoder.run(pred.skull_regressor.run(ts, 0.5), np.float32([[s["jaw"]]]), ts)[0]
            placed = sk.astype(np.float64) @ r["rotation"].T + r["translation"] * mm
            truth = sk_t.astype(np.float64) @ s["rot"].T + s["t"] * mm
            rows.append(dict(label=label, seed=seed, n=len(s["scan"]), t=dt, rot=rot_err(r["rotation"], s["rot"]),
                             face=float(np.median(face_err)), shape=float(np.abs(r["shape"] - s["shape"]).mean()),
                             mah=r["mahalanobis"], plausible=r["plausible"], bounds=int((np.abs(r["shape"]) >= 3.99).sum()),
                             skull_med=float(np.median(np.linalg.norm(placed - truth, axis=1))),
                             skull_ch=float(chamfer(placed, truth)), res=r["residual_mm"], pose_score=r["pose_score_mm"]))
            print(rows[-1], flush=True)
    refusals = []
    for name, (v, f) in non_faces().items():
        try:
            sf.fit_face_to_scan(v, f, m)
            refusals.append((name, "ACCEPTED"))
        except sf.NoFaceFound as e:
            refusals.append((name, str(e)))
    write(rows, refusals, speed(m), margins(m), cli_time(m), real_scans(pred, m))


def real_scans(pred, m):
    """Real head surfaces from outside the project that a registry package ships: MNE-Python's fsaverage scalp
    (mne/data/fsaverage/fsaverage-head.fif in the mne wheel; MRI RAS frame in metres: +y anterior, +z superior)
    with its nasion fiducial and inner-skull surface. Returns rows (empty when mne is not installed)."""
    try:
        import mne
    except ImportError:
        return []
    d = Path(mne.__file__).parent / "data" / "fsaverage"
    head = mne.read_bem_surfaces(str(d / "fsaverage-head.fif"), verbose=False)[0]
    inner = mne.read_bem_surfaces(str(d / "fsaverage-inner_skull-bem.fif"), verbose=False)[0]["rr"] * 1000.0
    fid = mne.io.read_fiducials(str(d / "fsaverage-fiducials.fif"), verbose=False)[0]
    nasion = [p["r"] for p in fid if p["ident"] == 2][0] * 1000.0
    t0 = time.process_time()
    r = sf.fit_face_to_scan(head["rr"], head["tris"], m, units="auto")
    dt = time.process_time() - t0
    ang = lambda a, b: float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1, 1))))  # noqa: E731
    shape = np.asarray(r["shape"], np.float32)[None]
    sk = pred.skull_decoder.run(pred.skull_regressor.run(shape, 0.5), np.float32([[r["jaw"][0]]]), shape)[0]
    skull = sk.astype(np.float64) @ r["rotation"].T + r["translation"] * 1000.0       # scan frame, mm
    # the inner skull lies inside the predicted (outer) skull by the vault's thickness: its distance to the
    # predicted skull over the vault (above the nasion), and the two tops
    vault = inner[inner[:, 2] > nasion[2] + 20.0]
    return [dict(name="MNE fsaverage scalp (MRI head surface, metres)", n=len(head["rr"]),
                 fwd=ang(r["rotation"][:, 2], [0, 1, 0]), up=ang(r["rotation"][:, 1], [0, 0, 1]),
                 nasion=float(np.linalg.norm(r["vertices"][168] * 1000.0 - nasion)), res=r["residual_mm"],
                 inl=r["inlier_fraction"], mah=r["mahalanobis"], lim=r["mahalanobis_limit"], plausible=r["plausible"],
                 bounds=int((np.abs(r["shape"]) >= 3.99).sum()),
                 vault=float(np.median(cKDTree(skull).query(vault)[0])),
                 top=float(skull[:, 2].max() - inner[:, 2].max()), t=dt)]


def margins(m):
    """Each non-face's scores with the hard pose limit lifted: (name, pose score mm, final Mahalanobis or the
    reason it is refused without that limit)."""
    out = []
    hard = sf.NO_FACE_POSE_MM
    sf.NO_FACE_POSE_MM = 1e9
    try:
        for name, (v, f) in non_faces().items():
            try:
                r = sf.fit_face_to_scan(v, f, m)
                out.append((name, f"ACCEPTED (pose {r['pose_score_mm']:.2f} mm, Mahalanobis {r['mahalanobis']:.1f})"))
            except sf.NoFaceFound as e:
                out.append((name, e.reason))
    finally:
        sf.NO_FACE_POSE_MM = hard
    return out


def cli_time(m):
    """CPU time (user + sys, s) of the whole `cranio predict scan.ply` (process start, imports, bundle load, PLY
    read, fit, ONNX skull, writing) for the 100k-vertex head, Python CLI and C++ CLI, best of 2."""
    import resource
    out = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        s = make_scan(m, 1, "head", 100000)
        cranio.Mesh(s["scan"], s["faces"]).save(d / "scan.ply")
        cpp = Path(os.environ.get("CRANIO_CPP_BUILD", REPO / "cpp_runtime" / "build")) / "cranio-cli"
        for tag, cmd in (("Python", [sys.executable, "-m", "cranio"]), ("C++", [str(cpp)])):
            if tag == "C++" and not cpp.exists():
                continue
            best = float("inf")
            for i in range(2):
                r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                p = subprocess.run(["taskset", "-c", "0", *cmd, "predict", str(d / "scan.ply"), "-o", str(d / f"o{tag}{i}")],
                                   capture_output=True, text=True)
                r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                if p.returncode:
                    raise RuntimeError(p.stderr[-2000:])
                best = min(best, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime))
            out.append((tag, best))
    return out


def speed(m, runs=3):
    """Fit-only CPU time (no file reading, no bundle load, no ONNX) of a whole-head scan at 2k / 20k / 100k
    vertices: Python fit_face_to_scan and the C++ FitFaceToScan (benchmarks/scan_fit_bench.cc, built
    here with the project's flags), best of `runs`, one core."""
    out = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        exe = d / "sfbench"
        cc = subprocess.run(["g++", "-O3", "-DNDEBUG", "-ffp-contract=off", "-std=c++17",
                             f"-I{REPO / 'cpp_runtime' / 'include'}", f"-I{REPO / 'cpp_runtime' / 'src'}",
                             "-isystem", "/usr/include/eigen3", str(REPO / "benchmarks" / "scan_fit_bench.cc"),
                             str(REPO / "cpp_runtime" / "src" / "scan_fit.cc"), "-o", str(exe)],
                            capture_output=True, text=True)
        if cc.returncode:
            raise RuntimeError(cc.stderr[-2000:])
        f32 = lambda a: np.ascontiguousarray(a, "<f4").tobytes()  # noqa: E731
        mf = np.asarray(m["faces"], np.uint32)
        (d / "model.bin").write_bytes(np.int32([len(m["mean"]), len(m["shape_basis"]), len(m["expression_basis"]),
                                                len(mf)]).tobytes() + f32(m["mean"]) + f32(m["shape_basis"])
                                      + f32(m["expression_basis"]) + f32(m["jaw_weights"]) + f32(m["jaw_hinge"])
                                      + np.ascontiguousarray(mf, "<u4").tobytes())
        for n in (2000, 20000, 100000):
            s = make_scan(m, 1, "head", n)
            v = s["scan"].astype(np.float32).astype(np.float64)   # as the readers hand it over
            (d / "scan.bin").write_bytes(np.int32([len(v), len(s["faces"])]).tobytes()
                                         + np.ascontiguousarray(v, "<f8").tobytes()
                                         + np.ascontiguousarray(s["faces"], "<i8").tobytes())
            tp = []
            for _ in range(runs):
                t0 = time.process_time()
                sf.fit_face_to_scan(v, s["faces"], m)
                tp.append(time.process_time() - t0)
            r = subprocess.run(["taskset", "-c", "0", str(exe), str(d / "model.bin"), str(d / "scan.bin"), str(runs)],
                               capture_output=True, text=True)
            out.append((len(v), min(tp), float(r.stdout.split()[0]) if r.returncode == 0 else float("nan")))
            print(out[-1], flush=True)
    return out




def write(rows, refusals, times, margin_rows, cli_times, real_rows=()):
    lines = ["# Scan fit (issue #12)", "",
             "`benchmarks/scan_fit_eval.py`: `cranio.scan_fit.fit_face_to_scan` on synthetic subjects built from the "
             "default bundle's face model by `benchmarks/scan_fit_scans.py`: a whole head (the model's face, a scalp "
             "ellipsoid over the cranium, a neck cylinder cut open by the field of view), or the face only; remeshed "
             "to the vertex count shown, 4 holes of 8 mm, 0.2 mm noise, a random rigid placement (rotation and "
             "±300 mm), in the units shown and read with `units='auto'`. Skull error: the skull predicted from the "
             "fit against the same subject's true skull (the bundle's regressor and decoder at the true shape and "
             "jaw, placed with the true pose), per-vertex median and symmetric Chamfer (mean). "
             "Shape error: mean |coefficient error| in prior SDs.", "",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores shared with other jobs "
             f"(load average {os.getloadavg()[0]:.1f} at the time), one core and one BLAS thread; Python "
             f"{platform.python_version()}, numpy {np.__version__}.", "",
             "| scan | vertices | pose err ° | face median mm | shape err SD | Mahalanobis | at ±4 SD | "
             "skull median mm | skull Chamfer mm | residual mm | time s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['label']} (seed {r['seed']}) | {r['n']} | {r['rot']:.2f} | {r['face']:.2f} | {r['shape']:.2f} | "
                     f"{r['mah']:.1f}{'' if r['plausible'] else ' (implausible)'} | {r['bounds']} | {r['skull_med']:.2f} | "
                     f"{r['skull_ch']:.2f} | {r['res']:.2f} | {r['t']:.2f} |")
    if real_rows:
        lines += ["", "A real head surface from outside the project (a registry package's data, read with `units='auto'`): "
                  "forward / up: angle of the fitted head's +z / +y to the MRI frame's anterior / superior axis (the MRI "
                  "frame is not the face model's, so a few degrees of pitch are the frame's); nasion: fitted face vertex "
                  "168 (between the eyes) to the MRI's nasion fiducial; vault: median distance of the fsaverage inner "
                  "skull (above the nasion + 20 mm) to the predicted skull, top: predicted skull top minus inner-skull "
                  "top (the vault's thickness, ~5-10 mm in a real head, would make both positive):", "",
                  "| scan | vertices | forward ° | up ° | nasion mm | residual mm | inliers | Mahalanobis (limit) | at ±4 SD "
                  "| vault mm | top mm | time s |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['name']} | {r['n']} | {r['fwd']:.1f} | {r['up']:.1f} | {r['nasion']:.1f} | {r['res']:.2f} | "
                  f"{r['inl']:.2f} | {r['mah']:.1f} ({r['lim']:.2f}){'' if r['plausible'] else ' implausible'} | "
                  f"{r['bounds']} | {r['vault']:.1f} | {r['top']:+.1f} | {r['t']:.2f} |" for r in real_rows]
    lines += ["", "Scans with no face in them (exit 3 from the CLI):", "", "| scan | result |", "|---|---|"]
    lines += [f"| {n} | {msg} |" for n, msg in refusals]
    lines += ["", "The same non-faces with the hard 3.5 mm pose limit lifted (what refuses them then):", "",
              "| scan | result |", "|---|---|"]
    lines += [f"| {n} | {msg} |" for n, msg in margin_rows]
    ps = [r["pose_score"] for r in rows]
    lines += ["", f"Faces above: rigid pose score {min(ps):.2f}-{max(ps):.2f} mm, Mahalanobis "
              f"{min(r['mah'] for r in rows):.1f}-{max(r['mah'] for r in rows):.1f} (limit about 9.45 for K = 52)."]
    lines += ["", "Fit CPU time alone (whole-head scan, best of 3, one core, `taskset -c 0`; no file reading, bundle "
              "load or ONNX; C++: benchmarks/scan_fit_bench.cc, CLOCK_PROCESS_CPUTIME_ID):", "",
              "| vertices | Python s | C++ s |", "|---|---|---|"]
    lines += [f"| {n} | {tp:.2f} | {tc:.2f} |" for n, tp, tc in times]
    lines += ["", "Whole `predict scan.ply` CPU time (user + sys of the process: start, imports, bundle load, PLY read, "
              "fit, ONNX skull, writing), 100k-vertex head, best of 2, one core:", "", "| CLI | CPU s |", "|---|---|"]
    lines += [f"| {tag} | {t:.2f} |" for tag, t in cli_times]
    lines += ["", f"Load average at the end of the run: {os.getloadavg()[0]:.1f} (2 cores shared with other helpers' "
              "builds and tests; CPU times are less affected than wall times, but shared caches still slow them).", "",
              "Notes:", "",
              "- Every fit above found the face's pose (within 2 degrees); none put the mean face facing down or onto "
              "the scalp, and the shapes stay inside the prior (Mahalanobis distance below the chi(K) 99.9 % limit, "
              "about 9.5 for K = 52). The skull error floor is the MAP prior's shrinkage: the new face model has "
              "components the surface barely observes, and the prior shrinks them towards the mean by design.",
              "- Not measured here: the skull against the same subject's photo path (that needs rendered photos of "
              "these synthetic subjects); the subjects are the face model's own, so the shape error is the fit's, not "
              "the model's. One real head from outside the project is measured (table above, MNE's fsaverage scalp, "
              "shipped in the mne wheel; tests/test_scan_fit.py skips it without mne): the pose is right (face "
              "anterior, head upright, nose bridge 5 mm from the MRI nasion, 95 % inliers), but the shape comes out "
              "beyond the prior (fsaverage is a 40-subject average, an unusually smooth face) and the predicted skull's "
              "vault sits below the real inner skull's top: the skull from this face is flagged implausible, and "
              "rightly so. Other registry data looked at and not usable: trimesh's models are not in its wheel; the "
              "MediaPipe canonical face is the model's own topology.",
              "- Speed (issue #12 item 4, <= 1 s per 100k-vertex fit on one core). Session 6 (commit 69ad3bf -> "
              "6e620d9): the pose search ranks its 840 candidates against a 4 mm voxel thinning of the scan, the jaw "
              "derivative is one O(P*B) difference, C++ forms the normal equations by a symmetric rank update in "
              "reused workspaces. Session 7, Python only (the algorithm and its results are unchanged, so C++ is "
              "too): the MAP fit's closest points are tracked between steps (TrackedClosest: a model sample keeps "
              "its 3 nearest scan vertices and only the triangles that can still hold its closest point, and is "
              "searched afresh once it moved 0.1 mm or its 3 nearest vertices could have changed: bit for "
              "bit the untracked search; on the dense head a third of the samples are searched afresh per step, "
              "on the 2k head a half), the normal equations are formed in the head frame (the design kept as [P,3,B], "
              "no rotated Jacobian), and the 24 pose ICPs run batched (one k-d tree query per iteration). "
              "Tried and not kept (session 6): 24 steps with a faster prior ramp "
              "(the low-poly head of seed 1 then ends with its jaw half-open, 13 mm p95 face error instead of 4.2); "
              "8 instead of 24 ICP-refined pose candidates (faces unchanged, but on a sphere the principal axes are "
              "arbitrary and Python and C++ refine different candidates, so their refusal reasons differ). The MAP "
              "fit does not converge to its 1e-3 step test before 40 steps (its later steps still move coefficients "
              "by 0.01-0.05 SD as pairs change), so an early stop would change results. Per-fit times vary by about "
              "30 % between runs on this shared machine, more under heavy load.",
              "- Session 7 (load average 8-9; session 6's run at 2.0): the unchanged C++ fit took 0.47 / 0.61 / 0.93 s "
              "against 0.36 / 0.57 / 0.75 s in session 6, Python went 0.96 / 1.21 / 1.61 -> 0.93 / 1.07 / 1.50 s; then "
              "the pose search's near_points prefilter (dee2305): Python 1.44 s, C++ 0.86 s at 100k (load 5.5-7).",
              "- Session 8, Python only, the same algorithm (so C++ is unchanged): every change gives the previous results "
              "bit for bit (fits at 2k / 20k / 100k compared array by array with the previous module) except the MAP "
              "step's normal matrix, now summed by blocks, which moves a fit by rounding-level amounts as another BLAS "
              "would (the table above against session 7's: no entry worse by more than 0.02, e.g. whole head seed 1 "
              "pose 0.87 -> 0.89 deg, skull Chamfer 1.62 -> 1.64 mm, the dense head's seed 1 skull median 1.91 -> 1.87 "
              "mm; refusals unchanged; MNE fsaverage: one more coefficient at the bound; C++ parity test, largest differences shape 0.076, expression 0.042 against a "
              "tolerance of 0.05, skull vertices 0.39 mm). Closest-point tests coordinate-major (np.take gathers, each "
              "of Ericson's regions evaluated on its own candidates), a re-searched sample's points reused in its step, "
              "equal-distance ties resolved only where they occur; the point-to-point normal matrix's coefficient "
              "block from Gram matrices of the basis precomputed once, less the left-out samples; one reused design "
              "buffer and einsum point-to-plane rows; ScanSurface keeps vertex -> triangles as compressed rows (one sort "
              "of bit keys) and finds boundary vertices and face normals only where the queries ask; k-d trees with "
              "32-point leaves; the support points by a chunked argmax; the voxel thinning without a sort; score_fit "
              "from the tracked search. The session-start scan_fit.py (scratch copy) and the new one interleaved in "
              "one process, one core, best of 5: at load 1.2-1.4, 2k 0.94 -> 0.64 s, 20k 0.99 -> 0.69 s, 100k 1.58 -> "
              "0.97 s (medians 1.76 -> 1.04 s; the unchanged C++ fit 0.45 / 0.57 / 0.84 s in the same run); at load 5, "
              "100k 1.72 -> 1.15 s (C++ 0.89 s). So the 100k Python fit meets the 1 s target on a quiet machine (the "
              "timing table above: 0.93 s, C++ 0.82 s, load 1.0) and is 1.1-1.3x the C++ fit; at load 5 it is over. "
              "Tried and not kept: tracking each sample's candidate triangles apart from its k-d search (18.6k -> 10.9k "
              "re-searched rows on the dense head, but as many triangle tests: no faster); a wider tracking slack (0.2 "
              "/ 0.3 mm: fewer searches, more triangles per step: slower); skipping the ICP's k-d queries of points over "
              "10 mm from the scan (exact, but its grid costs what it saves); ICP of the 24 pose candidates against the "
              "4 mm thinning and only the winner refined on the full scan (an algorithm change: pose search 0.33 -> "
              "0.28 s, poses as good, but the box's pose score drops from 3.58 to 3.52 mm, too near the 3.5 mm hard "
              "limit for Python and C++ to keep refusing it for the same reason). Left in it (100k): the MAP fit "
              "about 57 % (40 steps of ~9 ms closest points, a third of the samples re-searched, and ~7 ms normal "
              "equations), the pose search about 30 % (k-d queries: 49k coarse, 8 x 5.6k ICP, the 24 re-scores), "
              "ScanSurface about 5 %.",
              "- Refusal: a rigid placement over 3.5 mm is no face (hard), and so is one over 2.8 mm that the MAP fit "
              "closes only with an implausible shape (Mahalanobis over the limit). The box's rigid residual sits "
              "just over the hard limit, but it needs Mahalanobis 14 to fit, so the second rule refuses it with "
              "margin (0.8 mm on the pose score, 1.5x on the distance); faces keep 0.7 mm to 2.8 mm and 1.6x to "
              "the limit. The sphere and random points are refused by the final fit's residual (2.6 and 8.8 mm "
              "against 2.5) even without the pose limits; the hand and collinear points by the spread test. A "
              "genuine face with an implausible shape and a poor placement (over 2.8 mm) would now be refused "
              "rather than flagged.",
              ""]
    (REPO / "benchmarks" / "results" / "scan_fit.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
