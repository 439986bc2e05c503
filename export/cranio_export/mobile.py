"""The mobile bundle: ORT-format models, fp16 weight storage where the accuracy holds, and the
required_operators.config for a reduced ONNX Runtime build.

    python -m cranio_export.mobile --bundle sdk/cranio/models/default --out sdk/cranio/models/mobile

For every model of the source bundle:

1. an ORT-format copy of the float32 model (``onnxruntime.tools.convert_onnx_models_to_ort``, Fixed style,
   level "all"), kept under build/mobile/ort_fp32/;
2. reduced variants: every float32 initializer with >= 256 elements that float16 represents to within
   FP16_MAX_ROUNDING (5e-3) is stored as float16 and cast back
   to float32 by a Cast node (weight-only fp16: the arithmetic stays float32, inputs/outputs keep the
   contract's dtypes). It is converted with the same tool at level "disable", because ORT's constant
   folding would otherwise fold the Casts and store float32 weights again (the runtime may still fold
   them in memory when it loads the model); and, for models holding a matrix of >= 1M weights (the skull
   decoder's PCA basis), weight-only int8 of those matrices (per-row scales, DequantizeLinear); and
   int8w_mixed: int8 for the conv kernels / matrices (>= MIN_MIXED_ELEMS) picked one by one, cheapest
   first, while the measured change stays within MIXED_MARGIN of the tolerance (mixed_int8).
   Before the rewrites the graph is pre-folded (ORT's basic optimisations, prefold) and every variant gets
   short tensor names without doc strings or value_info (compact_names): both lossless, and they cut
   the ORT-format overhead (the 478-point landmarker: 3.45 -> 3.05 MB as fp16w).

The smallest variant whose outputs stay within the tolerance below against the float32 model goes into
the bundle on realistic inputs (photos for detector/landmarker, the landmarker's output for
face_fit, N(0,1) coefficients for the decoders and the regressor); the float32 .ort copy is the fallback.
The accuracy report lands in build/mobile/report.json and is printed.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from .bundle_writer import _session, read_array, validate_bundle, write_bundle

REPO = Path(__file__).resolve().parents[2]
MIN_FP16_ELEMS = 256
MIN_INT8_ELEMS = 65_536
# Share of an int8 matrix's rows (largest scales first) kept in float16 by the int8w_fp16head variant
# (0.3 on the skull basis: 0.03 mm instead of 0.36 mm for all-int8, 1.4 MB smaller than fp16).
FP16_HEAD = 0.3
# 5 um on mm-valued bases (the face model's, up to ~10 mm/SD); mean meshes (~100 mm, fp16 step 0.06 mm) stay float32
FP16_MAX_ROUNDING = 5e-3
# Optional models the mobile bundle leaves out, with the reason recorded in its manifest.
MOBILE_OMIT = {"detector_full": "size: 2.2 MB of the 8 MiB budget, and phone apps see near faces (selfie or rear "
                                "camera at arm's length), which the short-range detector covers; use the default "
                                "bundle for small or distant faces",
              "landmarker_attention": "size: the 478-point attention mesh (refine_landmarks) would take ~2.7 MB "
                                      "(int8w_mixed) of the 8 MiB budget beside the 468-point landmarker; use the "
                                      "default bundle for refined landmarks with the iris"}
MAX_BYTES = 8 * 2 ** 20
# Largest acceptable max-abs change per model output (units: px for image-space outputs, mm for vertices,
# SD units for coefficients, probability for scores). Discrete outputs (number of boxes) must not change.
TOLERANCE = {
    "detector": {"boxes": 0.5, "keypoints": 0.5, "scores": 2e-3, "rois": 0.05},
    "detector_full": {"boxes": 0.5, "keypoints": 0.5, "scores": 2e-3, "rois": 0.05},
    # landmark_rois / roll_offset / in_image follow the landmarks (re-crop decision inputs; deg, fraction)
    "landmarker": {"landmarks": 0.1, "presence": 2e-3, "landmark_rois": 0.05, "roll_offset": 0.5,
                   "in_image": 0.01},
    # face_fit: 0.05 SD is 6 % of the fit's own shape error (RMSE ~0.8 SD, benchmarks/results/face_fit.md)
    "face_fit": {"shape": 0.05, "expression": 0.05, "jaw": 2e-3, "rotation": 2e-3, "translation": 0.1, "scale": 1e-3},
    "skull_regressor": {"skull_coeffs": 0.01},
    "skull_decoder": {"vertices": 0.25},  # int8 basis; the model's own error is ~1-2 mm
}


def fp16_weights(model: onnx.ModelProto, min_elems: int = MIN_FP16_ELEMS) -> tuple[onnx.ModelProto, int]:
    """Store large float32 (or float64: the face decoder computes in double) initializers as float16 + a
    Cast back to their type; returns (model, count)."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    taken = {n for node in g.node for n in node.output} | {i.name for i in g.initializer}
    casts, new_inits, count = [], [], 0
    for init in list(g.initializer):
        if init.data_type not in (TensorProto.FLOAT, TensorProto.DOUBLE) or int(np.prod(init.dims)) < min_elems:
            continue
        a = numpy_helper.to_array(init)
        # Keep float32 where float16 rounding would move a value by more than 5e-3 (e.g. mean meshes in mm,
        # where float16's spacing at 100 mm is 0.06 mm); convolution and MLP weights are far below that.
        with np.errstate(over="ignore"):
            if not np.all(np.abs(a.astype(np.float16).astype(a.dtype) - a) <= FP16_MAX_ROUNDING):
                continue
        name16 = init.name + "__fp16"
        assert name16 not in taken
        new_inits.append(numpy_helper.from_array(a.astype(np.float16), name16))
        casts.append(helper.make_node("Cast", [name16], [init.name], to=init.data_type, name=init.name + "__cast"))
        g.initializer.remove(init)
        count += 1
    g.initializer.extend(new_inits)
    for c in reversed(casts):
        g.node.insert(0, c)
    onnx.checker.check_model(m)
    return m, count


def int8_weights(model: onnx.ModelProto, min_elems: int = MIN_INT8_ELEMS,
                 fp16_head: float = 0.0) -> tuple[onnx.ModelProto, int]:
    """Weight-only int8 for the largest matrices and convolution kernels (symmetric scales per row /
    output channel, DequantizeLinear back to float32); smaller float initializers are left to
    fp16_weights. Returns (model, count).

    ``fp16_head`` > 0 keeps that share of each matrix's rows, those with the largest scales, in their
    float16/float32 storage: in a PCA basis the leading components have the largest SDs, hence the
    largest int8 steps, and they carry most of the rounding error of the decoded vertices."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    nodes, count = [], 0
    for init in list(g.initializer):
        if init.data_type not in (TensorProto.FLOAT, TensorProto.FLOAT16) or len(init.dims) < 2 \
                or int(np.prod(init.dims)) < min_elems:
            continue
        src = numpy_helper.to_array(init)
        a = src.astype(np.float64)
        row_max = np.abs(a).reshape(len(a), -1).max(1)
        head = np.sort(np.argsort(-row_max, kind="stable")[:int(np.ceil(fp16_head * len(a)))])
        tail = np.setdiff1d(np.arange(len(a)), head)
        name = init.name
        scale = np.maximum(row_max[tail], 1e-30) / 127.0
        q = np.clip(np.round(a[tail] / scale.reshape(-1, *[1] * (a.ndim - 1))), -127, 127).astype(np.int8)
        g.initializer.remove(init)
        g.initializer.extend([numpy_helper.from_array(q, name + "__q"),
                              numpy_helper.from_array(scale.astype(np.float32), name + "__scale"),
                              numpy_helper.from_array(np.zeros(len(scale), np.int8), name + "__zp")])
        tail_out = name if not len(head) else name + "__tail"
        dq_out = tail_out if init.data_type == TensorProto.FLOAT else name + "__f32"
        nodes.append(helper.make_node("DequantizeLinear", [name + "__q", name + "__scale", name + "__zp"],
                                      [dq_out], axis=0, name=name + "__dq"))
        if dq_out != tail_out:  # keep the consumers' float16 input type
            nodes.append(helper.make_node("Cast", [dq_out], [tail_out], to=TensorProto.FLOAT16,
                                          name=name + "__tofp16"))
        if len(head):
            g.initializer.append(numpy_helper.from_array(src[head], name + "__head"))
            order = np.argsort(np.concatenate([head, tail]))  # rows of [head; tail] back in place
            stacked = name + "__stacked" if np.any(order != np.arange(len(a))) else name
            nodes.append(helper.make_node("Concat", [name + "__head", tail_out], [stacked], axis=0,
                                          name=name + "__concat"))
            if stacked != name:
                g.initializer.append(numpy_helper.from_array(order.astype(np.int64), name + "__order"))
                nodes.append(helper.make_node("Gather", [stacked, name + "__order"], [name], axis=0,
                                              name=name + "__reorder"))
        count += 1
    for n in reversed(nodes):
        g.node.insert(0, n)
    onnx.checker.check_model(m)
    return m, count


# Per-tensor int8 (the int8w_mixed variant): candidates are conv kernels / matrices of >= MIN_MIXED_ELEMS
# weights; each is quantised alone and measured, then they are added cheapest-first (error per byte saved)
# while the combined change of every output stays within MIXED_MARGIN of its tolerance (headroom for
# photos beyond the reference set). Measured on the 478-point attention mesh as the mobile landmarker (a
# scratch build, 08:18 UTC): fp16w .ort 3.06 MB, all-int8 moves landmarks 1 px; int8w_mixed 2.71 MB / 0.035 px
# with a margin of 0.6, 2.77 MB / 0.024 px with 0.3 (bundle 7.71 MiB); on 53 rolled (+-30 deg) / rescaled
# (0.5-2x) crops of the fixtures up to 0.13 px (0.6) and 0.11 px (0.3).
MIN_MIXED_ELEMS = 4096
MIXED_MARGIN = 0.3


def compact_names(model: onnx.ModelProto) -> onnx.ModelProto:
    """Lossless size cut for the ORT format: every intermediate tensor and initializer gets a short hex
    name, node names and doc strings go, and value_info is dropped (ORT infers it again). The graph's
    inputs/outputs (the contract) and metadata_props (read by the runtimes and the manifest) stay."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    keep = {i.name for i in g.input} | {o.name for o in g.output}
    new: dict[str, str] = {}

    def short(x: str) -> str:
        if not x or x in keep:
            return x
        return new.setdefault(x, format(len(new), "x") + "_")  # the "_" keeps them apart from graph names

    for init in g.initializer:
        init.name, init.doc_string = short(init.name), ""
    for n in g.node:
        if any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS) for a in n.attribute):
            return model  # subgraphs capture outer names implicitly: leave such models as they are
        n.input[:] = [short(x) for x in n.input]
        n.output[:] = [short(x) for x in n.output]
        n.name, n.doc_string = "", ""
    del g.value_info[:]
    g.doc_string = ""
    onnx.checker.check_model(m)
    return m


def prefold(model: onnx.ModelProto) -> onnx.ModelProto:
    """ORT's basic graph optimisations (constant folding, redundant node elimination: what every session
    does when it loads the model) applied before the fp16/int8 rewrites, so the .ort stores ~20 % fewer
    nodes (the fp16 variants are converted at level "disable", which would otherwise keep them all)."""
    import tempfile

    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as td:
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        so.optimized_model_filepath = str(Path(td) / "opt.onnx")
        so.log_severity_level = 3
        ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
        out = onnx.load(so.optimized_model_filepath)
    used = {n.domain or "" for n in out.graph.node} | {""}
    keep = [o for o in out.opset_import if (o.domain or "") in used]
    del out.opset_import[:]
    out.opset_import.extend(keep)
    del out.metadata_props[:]
    out.metadata_props.extend(model.metadata_props)
    onnx.checker.check_model(out)
    return out


def mixed_candidates(model: onnx.ModelProto) -> dict[str, int]:
    """{initializer: element count} of the float kernels int8_selected can quantise."""
    return {i.name: int(np.prod(i.dims)) for i in model.graph.initializer
            if i.data_type in (TensorProto.FLOAT, TensorProto.FLOAT16) and len(i.dims) >= 2
            and int(np.prod(i.dims)) >= MIN_MIXED_ELEMS}


def int8_selected(model: onnx.ModelProto, names) -> onnx.ModelProto:
    """Weight-only int8 (symmetric, per output channel) of the named initializers. A float16-stored
    weight's Cast back to float32 becomes the DequantizeLinear itself, so the graph gains no node."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    names = set(names)
    consumers: dict[str, list] = {}
    for n in g.node:
        for x in n.input:
            consumers.setdefault(x, []).append(n)
    for init in [i for i in g.initializer if i.name in names]:
        a = numpy_helper.to_array(init).astype(np.float64)
        scale = np.maximum(np.abs(a).reshape(len(a), -1).max(1), 1e-30) / 127.0
        q = np.clip(np.round(a / scale.reshape(-1, *[1] * (a.ndim - 1))), -127, 127).astype(np.int8)
        name = init.name
        g.initializer.remove(init)
        g.initializer.extend([numpy_helper.from_array(q, name + "q"), numpy_helper.from_array(scale.astype(np.float32), name + "s"),
                              numpy_helper.from_array(np.zeros(len(scale), np.int8), name + "z")])
        cs = consumers.get(name, [])
        cast = cs[0] if len(cs) == 1 and cs[0].op_type == "Cast" and \
            next(at.i for at in cs[0].attribute if at.name == "to") == TensorProto.FLOAT else None
        if init.data_type == TensorProto.FLOAT16 and cast is not None:
            out = cast.output[0]
            g.node.remove(cast)
            g.node.insert(0, helper.make_node("DequantizeLinear", [name + "q", name + "s", name + "z"], [out], axis=0))
        else:
            dq = name if init.data_type == TensorProto.FLOAT else name + "f"
            g.node.insert(0, helper.make_node("DequantizeLinear", [name + "q", name + "s", name + "z"], [dq], axis=0))
            if dq != name:
                g.node.insert(1, helper.make_node("Cast", [dq], [name], to=TensorProto.FLOAT16))
    onnx.checker.check_model(m)
    return m


def _rel_change(ref_sess, model: onnx.ModelProto, feeds: list[dict], ref_out: list, tol: dict) -> float:
    """Largest output change as a fraction of its tolerance (inf for a shape change or a zero tolerance)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = so.inter_op_num_threads = 1
    so.log_severity_level = 3
    s = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    names = [o.name for o in ref_sess.get_outputs()]
    worst = 0.0
    for f, ra in zip(feeds, ref_out):
        for n, x, y in zip(names, ra, s.run(names, f)):
            if x.shape != y.shape:
                return float("inf")
            if x.size:
                d = float(np.abs(x.astype(np.float64) - y.astype(np.float64)).max())
                if d > 0:
                    worst = max(worst, d / tol[n] if tol.get(n, 0.0) > 0 else float("inf"))
    return worst


def mixed_int8(model: onnx.ModelProto, ref_path: Path, feeds: list[dict], tol: dict, log=print) -> tuple[onnx.ModelProto, int]:
    """Greedy per-tensor int8 selection measured on the reference feeds (see MIXED_MARGIN)."""
    cands = mixed_candidates(model)
    if not cands or not tol:
        return model, 0
    ref = _session(ref_path)
    ref_out = [ref.run(None, f) for f in feeds]
    alone = {n: _rel_change(ref, int8_selected(model, [n]), feeds, ref_out, tol) for n in cands}
    # A kernel whose int8 copy changes no output on the reference inputs is not measured by them (the
    # detector's large-anchor branch on photos of mid-sized faces): it stays float16.
    order = sorted((n for n in cands if 0 < alone[n] <= MIXED_MARGIN), key=lambda n: (alone[n] / cands[n], n))
    chosen: list[str] = []
    for n in order:
        if _rel_change(ref, int8_selected(model, chosen + [n]), feeds, ref_out, tol) <= MIXED_MARGIN:
            chosen.append(n)
    log(f"[mobile] int8w_mixed: {len(chosen)} of {len(cands)} kernels int8 "
        f"({sum(cands[n] for n in chosen)} of {sum(cands.values())} weights)")
    return (int8_selected(model, chosen) if chosen else model), len(chosen)


def convert_to_ort(src_dir: Path, out_dir: Path, level: str) -> dict[str, Path]:
    """Official converter on every .onnx in src_dir; returns {stem: .ort path} and writes the config."""
    env = dict(os.environ, ORT_CONVERT_ONNX_MODELS_TO_ORT_OPTIMIZATION_LEVEL=level)
    if out_dir.exists():
        shutil.rmtree(out_dir)
    cmd = [sys.executable, "-m", "onnxruntime.tools.convert_onnx_models_to_ort", str(src_dir), "--output_dir",
           str(out_dir), "--optimization_style", "Fixed", "--target_platform", "arm"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"convert_onnx_models_to_ort failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    suffix = "" if level == "all" else f".{level}"
    out = {}
    for p in src_dir.glob("*.onnx"):
        o = out_dir / f"{p.stem}{suffix}.ort"
        if not o.is_file():
            raise RuntimeError(f"{o}: converter did not produce it")
        out[p.stem] = o
    return out


def _reference_inputs(bundle_dir: Path, manifest: dict, rng: np.random.Generator) -> dict[str, list[dict]]:
    """Realistic feeds per model, chained through the float32 bundle where a stage needs one."""
    import cv2

    photos = sorted((REPO / "tests" / "fixtures" / "photos").glob("*.png"))
    images = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in photos]
    feeds: dict[str, list[dict]] = {}
    thr = np.array([0.5], np.float32)
    models = manifest["models"]
    rois_all = []
    for key in ("detector", "detector_full"):
        if key in models:
            feeds[key] = [{"image": im, "score_threshold": thr} for im in images]
            if key == "detector":
                sess = _session(bundle_dir / models[key]["file"])
                rois_all = [sess.run(["rois"], f)[0] for f in feeds[key]]
    if "landmarker" in models:
        feeds["landmarker"] = [{"image": im, "rois": r} for im, r in zip(images, rois_all) if len(r)]
        lm_sess = _session(bundle_dir / models["landmarker"]["file"])
        lms = [lm_sess.run(["landmarks"], f)[0] for f in feeds["landmarker"]]
    else:
        lms = []
    if "face_fit" in models and lms:
        # the face fit takes the Face Mesh's 468 (the first 468 of a 478-point landmarker's)
        feeds["face_fit"] = [{"landmarks": np.concatenate(lms)[:, :468].astype(np.float32)}]
    k = manifest["num_shape"]
    n = 16
    if "skull_regressor" in models:
        feeds["skull_regressor"] = [{"shape": rng.normal(size=(n, k)).astype(np.float32),
                                     "sex": rng.choice([0.0, 0.5, 1.0], size=(n, 1)).astype(np.float32)}]
    if "skull_decoder" in models:
        dec = {"skull_coeffs": rng.normal(size=(n, manifest["num_skull_coeffs"])).astype(np.float32),
               "jaw": rng.uniform(0, 0.3, size=(n, 1)).astype(np.float32)}
        if any(t["name"] == "shape" for t in models["skull_decoder"]["inputs"]):
            # Skin clearance: a face shape and the skull the regressor gives for it (plus its typical
            # error), so the clearing works on the pairs it meets at run time, not on unrelated ones.
            shape = rng.normal(size=(n, k)).astype(np.float32)
            if "skull_regressor" in models:
                reg = _session(bundle_dir / models["skull_regressor"]["file"])
                c = reg.run(None, {"shape": shape, "sex": np.full((n, 1), 0.5, np.float32)})[0]
                dec["skull_coeffs"] = (c + rng.normal(0, 0.3, size=c.shape)).astype(np.float32)
            dec["shape"] = shape
        feeds["skull_decoder"] = [dec]
    return feeds


def compare(ref_path: Path, var_path: Path, feeds: list[dict]) -> dict[str, float]:
    a, b = _session(ref_path), _session(var_path)
    names = [o.name for o in a.get_outputs()]
    worst = {n: 0.0 for n in names}
    for f in feeds:
        ra, rb = a.run(None, f), b.run(None, f)
        for n, x, y in zip(names, ra, rb):
            if x.shape != y.shape:
                worst[n] = float("inf")  # e.g. a different number of detections
                continue
            if x.size:
                worst[n] = max(worst[n], float(np.abs(x.astype(np.float64) - y.astype(np.float64)).max()))
    return worst


def build_mobile_bundle(bundle_dir: Path, out: Path, work: Path, log=print) -> dict:
    bundle_dir, out, work = Path(bundle_dir), Path(out), Path(work)
    m = validate_bundle(bundle_dir, runtime=False)["manifest"]
    variant_names = ("fp32", "fp16w", "int8w", "int8w_fp16head", "int8w_mixed")
    fp32_src, fp16_src, int8_src, mixed_src, sel_src = (work / f"src_{v}" for v in variant_names)
    for d in (fp32_src, fp16_src, int8_src, mixed_src, sel_src):
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
    n16, n_sel = {}, {}
    models = {k: md for k, md in m["models"].items() if k not in MOBILE_OMIT}
    feeds = _reference_inputs(bundle_dir, m, np.random.default_rng(0))
    save = lambda model, path: onnx.save(compact_names(model), str(path))  # noqa: E731
    for key, md in models.items():
        src = bundle_dir / md["file"]
        save(onnx.load(str(src)), fp32_src / f"{key}.onnx")
        # pre-folding also folds Casts a source graph stores on purpose (the skull decoder's float16 basis,
        # its int32/float32 index tables become int64/double: +0.3 MB), so keep whichever fp16w graph is smaller
        reduced, n16[key] = min((fp16_weights(g) for g in (onnx.load(str(src)), prefold(onnx.load(str(src))))),
                                key=lambda r: compact_names(r[0]).ByteSize())
        save(reduced, fp16_src / f"{key}.onnx")
        q, n8 = int8_weights(reduced)
        if n8:
            save(q, int8_src / f"{key}.onnx")
            save(int8_weights(reduced, fp16_head=FP16_HEAD)[0], mixed_src / f"{key}.onnx")
        if feeds.get(key):
            sel, nsel = mixed_int8(reduced, src, feeds[key], TOLERANCE.get(key, {}), log)
            n_sel[key] = {"int8_kernels": nsel, "int8_candidates": len(mixed_candidates(reduced))}
            if nsel:
                save(sel, sel_src / f"{key}.onnx")
    ort32 = convert_to_ort(fp32_src, work / "ort_fp32", "all")
    ort16 = convert_to_ort(fp16_src, work / "ort_fp16w", "disable")
    ort8 = convert_to_ort(int8_src, work / "ort_int8w", "disable") if any(int8_src.glob("*.onnx")) else {}
    ort8h = convert_to_ort(mixed_src, work / "ort_int8w_fp16head", "disable") if ort8 else {}
    ort8s = convert_to_ort(sel_src, work / "ort_int8w_mixed", "disable") if any(sel_src.glob("*.onnx")) else {}
    report, chosen = {}, {}
    for key, md in models.items():
        ref = bundle_dir / md["file"]
        fds = feeds.get(key, [])
        if not fds:
            raise RuntimeError(f"mobile: no reference inputs for model '{key}'")
        tol = TOLERANCE.get(key, {})
        variants = {"fp32": ort32[key], "fp16w": ort16[key],
                    **({"int8w": ort8[key], "int8w_fp16head": ort8h[key]} if key in ort8 else {}),
                    **({"int8w_mixed": ort8s[key]} if key in ort8s else {})}
        entry = {"onnx_bytes": ref.stat().st_size, "fp16_initializers": n16[key], "tolerance": tol,
                 "reference_runs": len(fds), "variants": {},
                 **n_sel.get(key, {})}
        best = None
        for vname, vpath in variants.items():
            d = compare(ref, vpath, fds)
            ok = vname == "fp32" or all(d[n] <= tol.get(n, 0.0) for n in d)
            entry["variants"][vname] = {"bytes": vpath.stat().st_size, "max_abs_change": d, "within_tolerance": ok}
            if ok and (best is None or vpath.stat().st_size < variants[best].stat().st_size):
                best = vname
        chosen[key] = variants[best]
        entry["chosen"] = best
        report[key] = entry
        log(f"[mobile] {key}: onnx {ref.stat().st_size / 1e6:.2f} MB; " + "; ".join(
            f"{vn} {e['bytes'] / 1e6:.2f} MB max|Δ| {max(e['max_abs_change'].values()):.2e}"
            for vn, e in entry["variants"].items()) + f" -> {best}")
    # ONNX Runtime's converter writes other bytes for the same ONNX file on every run (2,368 of face_fit's 917k
    # bytes differ between two conversions of one input), so the manifest records the SHA-256 of the ONNX each
    # .ort was converted from, and where the bundle being replaced was converted from the same ONNX bytes its
    # .ort is kept: an unchanged model keeps its SHA-256, and with it its multi-view error model
    # (sdk/cranio/person_data is keyed by the face_fit's bytes)
    sources = {key: {"variant": report[key]["chosen"], "sha256": hashlib.sha256(
        (work / f"src_{report[key]['chosen']}" / f"{key}.onnx").read_bytes()).hexdigest()} for key in chosen}
    try:
        prev_sources = json.loads((out / "manifest.json").read_text()).get("ort_sources", {})
    except (OSError, ValueError):
        prev_sources = {}
    for key in chosen:
        prev = out / f"{key}.ort"
        if prev_sources.get(key) == sources[key] and prev.is_file():
            log(f"[mobile] {key}: converted from the same ONNX as {prev}: its bytes are kept")
            report[key]["kept_previous_bytes"] = True
            chosen[key] = prev
    # The reduced-build operator config must cover exactly the models shipped.
    cfg_dir = work / "chosen"
    if cfg_dir.exists():
        shutil.rmtree(cfg_dir)
    cfg_dir.mkdir(parents=True)
    for key, p in chosen.items():
        shutil.copyfile(p, cfg_dir / f"{key}.ort")
    cfg = work / "required_operators.config"
    _write_config(cfg_dir, cfg)
    arrays = {k: read_array(bundle_dir, m, k) for k in m["arrays"]}
    from .person_model import with_person_model  # the mobile face_fit's own multi-view error model

    arrays, person_extra = with_person_model(arrays, {}, cfg_dir / "face_fit.ort" if "face_fit" in models else None, log)
    # every optional model it leaves out, also those a base bundle predating them lacks (a complete bundle
    # names each contract model it does not ship)
    omitted = {k: why for k, why in MOBILE_OMIT.items() if k not in models}
    report["_omitted"] = omitted
    gone = {f"{k}.onnx" for k in omitted}
    licenses = [{**lic, "files": [f.replace(".onnx", ".ort") for f in lic.get("files", []) if f not in gone]}
                for lic in m["licenses"]]
    desc = m["description"] + (" MOBILE VARIANT: ORT-format models, float16 or int8 weight storage where the "
                               "accuracy holds (see the mobile section of docs/bundle.md); "
                               + "".join(f"no {k} (see 'omitted'); " for k in omitted)
                               + "required_operators.config lists the operators for a reduced ONNX Runtime build.")
    def write() -> None:  # again when the multi-view error model is measured below
        write_bundle(out, models={k: cfg_dir / f"{k}.ort" for k in models}, arrays=arrays, name="mobile",
                     omitted=omitted, version=m["version"], description=desc, licenses=licenses,
                     num_shape=m["num_shape"], num_expression=m["num_expression"],
                     num_skull_coeffs=m["num_skull_coeffs"], thresholds=m["thresholds"],
                     complete=m.get("complete", True), extra_files=[cfg],
                     extra={"model_format": "ort", "source_bundle": {"name": m["name"], "version": m["version"]},
                            "ort_sources": sources, **person_extra})

    write()
    if "face_fit" in models and not person_extra:  # a face_fit without a measured model (as build_bundle)
        from .person_model import measure

        if measure(out, work.parent / "anatomy", work.parent / "multiview_mobile.md", log):
            arrays, person_extra = with_person_model(arrays, {}, cfg_dir / "face_fit.ort", log)
            write()
    size = sum(p.stat().st_size for p in out.iterdir())
    report["_end_to_end"] = end_to_end_change(bundle_dir, out)
    log(f"[mobile] end to end on the photo fixtures: {report['_end_to_end']}")
    report["_total"] = {"bytes": size, "limit": MAX_BYTES, "source_bytes": sum(p.stat().st_size for p in bundle_dir.iterdir())}
    (work / "report.json").write_text(json.dumps(report, indent=1))
    res = REPO / "benchmarks" / "results"
    if res.is_dir() and out.resolve() == (REPO / "sdk" / "cranio" / "models" / "mobile").resolve():
        (res / "mobile_bundle.md").write_text("# Mobile bundle: sizes and accuracy change\n\nGenerated by "
                                              "`python -m cranio_export.mobile`.\n\n" + report_markdown(report))
    log(f"[mobile] {out}: {size / 2 ** 20:.2f} MiB (limit 8 MiB)")
    if size > MAX_BYTES:
        raise RuntimeError(f"{out}: mobile bundle is {size} bytes, over the 8 MiB limit")
    return report


def end_to_end_change(default_dir: Path, mobile_dir: Path) -> dict:
    """The whole photo pipeline run with both bundles on the committed photo fixtures: the largest
    landmark (px), skull-coefficient (SD) and skull-vertex (mm) differences of the best face."""
    import cranio

    photos = sorted((REPO / "tests" / "fixtures" / "photos").glob("*.png")) + [REPO / "sdk" / "cranio" / "samples" / "astronaut_640x480.jpg"]
    ref, mob = cranio.Predictor.from_bundle(default_dir), cranio.Predictor.from_bundle(mobile_dir)
    out = {"photos": len(photos), "landmarks_px": 0.0, "skull_coeffs_sd": 0.0, "skull_vertices_mm": 0.0, "faces_differ": 0}
    for ph in photos:
        a, b = ref.predict(str(ph)), mob.predict(str(ph))
        if len(a) != len(b):
            out["faces_differ"] += 1
            continue
        for fa, fb in zip(a, b):
            out["landmarks_px"] = max(out["landmarks_px"], float(np.abs(fa.landmarks - fb.landmarks).max()))
            out["skull_coeffs_sd"] = max(out["skull_coeffs_sd"], float(np.abs(fa.skull_coeffs - fb.skull_coeffs).max()))
            out["skull_vertices_mm"] = max(out["skull_vertices_mm"],
                                           float(np.linalg.norm(fa.skull.vertices - fb.skull.vertices, axis=1).max()))
    return out


def report_markdown(report: dict) -> str:
    lines = ["| model | float32 ONNX | ORT fp32 | ORT fp16w | ORT int8w | ORT int8w, 30 % rows fp16 | "
             "ORT int8w per kernel (int8 kernels / candidates) | shipped | max abs change of the shipped variant |",
             "|---|---|---|---|---|---|---|---|---|"]
    for key, e in report.items():
        if key.startswith("_"):
            continue
        v = e["variants"]
        cell = lambda n: f"{v[n]['bytes'] / 1e6:.2f} MB" + ("" if v[n]["within_tolerance"] else " (out of tol.)") \
            if n in v else "–"  # noqa: E731
        ch = v[e["chosen"]]["max_abs_change"]
        sel = lambda e: f" ({e['int8_kernels']} / {e['int8_candidates']})" if "int8_kernels" in e else ""  # noqa: E731
        lines.append(f"| {key} | {e['onnx_bytes'] / 1e6:.2f} MB | {cell('fp32')} | {cell('fp16w')} | {cell('int8w')} | "
                     f"{cell('int8w_fp16head')} | {cell('int8w_mixed')}{sel(e)} | {e['chosen']} | " + ", ".join(f"{n} {x:.2g}" for n, x in ch.items()) + " |")
    t = report["_total"]
    e2e = report.get("_end_to_end")
    if e2e:
        lines += ["", f"End to end (default vs mobile bundle, the whole photo pipeline on {e2e['photos']} photo fixtures, "
                      f"best face): landmarks differ by at most {e2e['landmarks_px']:.3f} px, skull coefficients by "
                      f"{e2e['skull_coeffs_sd']:.4f} SD, skull vertices by {e2e['skull_vertices_mm']:.3f} mm; "
                      f"photos with a different number of faces: {e2e['faces_differ']}."]
    lines += ["", "Every ORT file has short tensor names and no doc strings or value_info (`compact_names`, lossless); "
                  "the fp16w/int8 variants start from ORT's basic pre-folding of the graph where that is smaller "
                  "(`prefold`). int8w per kernel: int8 for the kernels (>= "
                  f"{MIN_MIXED_ELEMS} weights) picked cheapest first (change per byte saved, each measured alone) while "
                  f"every output stays within {MIXED_MARGIN:.0%} of its tolerance on the reference inputs; kernels "
                  "those inputs do not measure (no output changes) stay fp16."]
    omitted = report.get("_omitted")
    if omitted:
        lines += ["", "Left out of the mobile bundle: " + "; ".join(f"`{k}` ({v})" for k, v in omitted.items()) + "."]
    lines += ["", f"Mobile bundle total {t['bytes'] / 2 ** 20:.2f} MiB (limit 8 MiB); default bundle "
                  f"{t['source_bytes'] / 2 ** 20:.2f} MiB. Changes are max |mobile − float32 ONNX| over the reference "
                  "inputs: px for boxes/keypoints/landmarks/translation, mm for vertices, SD units for skull/face "
                  "coefficients, probability for scores/presence, rad for angles."]
    return "\n".join(lines) + "\n"


def _write_config(ort_dir: Path, cfg: Path) -> None:
    from onnxruntime.tools.ort_format_model import create_config_from_models

    create_config_from_models(sorted(ort_dir.glob("*.ort")), cfg, enable_type_reduction=False)
    # Paths of the temporary build folder are noise in a committed file.
    lines = [ln for ln in cfg.read_text().splitlines() if not ln.startswith("# - ")]
    cfg.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=REPO / "sdk" / "cranio" / "models" / "default")
    ap.add_argument("--out", type=Path, default=REPO / "sdk" / "cranio" / "models" / "mobile")
    ap.add_argument("--work", type=Path, default=REPO / "build" / "mobile_work")
    a = ap.parse_args(argv)
    build_mobile_bundle(a.bundle, a.out, a.work)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
