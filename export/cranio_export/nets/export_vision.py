"""Export the detector (short + full range) and landmarker graphs to ONNX.

    python -m cranio_export.nets.export_vision --out build/vision

Writes detector.onnx, detector_full.onnx, landmarker.onnx and landmarker_attention.onnx with the inputs/outputs of
docs/contract.md, metadata_props on each file, and checks that each loads and runs in
onnxruntime with ORT_ENABLE_ALL.
"""
from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import numpy as np
import onnx
import torch

from .blazeface import FULL_RANGE, MAX_DETECTIONS, NMS_IOU, SHORT_RANGE, FaceDetector
from .facemesh import IRIS_RANGES, NUM_LANDMARKS, NUM_REFINED, FaceLandmarker
from .tflite_weights import MEDIAPIPE_VERSION, MODEL_FILES, MODEL_SHA256

VERSION = "0.1.0"
OPSET = 17
LICENSE = "Apache-2.0"
CREDIT = f"MediaPipe BlazeFace / Face Mesh (model files of mediapipe {MEDIAPIPE_VERSION}), Google LLC, Apache-2.0"
SOURCE = (f"tflite weights from the PyPI mediapipe=={MEDIAPIPE_VERSION} wheel "
          "(mediapipe/modules/face_detection, mediapipe/modules/face_landmark)")
MODEL_CARDS = {
    "detector": "https://mediapipe.page.link/blazeface-mc",
    # the full-range model card is linked from the MediaPipe Face Detector task page
    "detector_full": "https://ai.google.dev/edge/mediapipe/solutions/vision/face_detector",
    "landmarker": "https://mediapipe.page.link/facemesh-mc",
}
IMAGE_CONVENTION = ("image: uint8 [H,W,3] RGB, any H,W >= 1; pixel coordinates have the origin at the "
                    "top-left corner of the top-left pixel (pixel centres at half-integers)")


def _detector_meta(cfg) -> dict:
    return {
        "name": cfg.key,
        "description": (f"{cfg.description}. Letterbox (zero padding) + [-1,1] normalisation, SSD "
                        f"anchor decoding, MediaPipe weighted NMS (IoU {NMS_IOU}, at most "
                        f"{MAX_DETECTIONS} faces) and the landmarker ROI affine are inside the graph."),
        "inputs": (IMAGE_CONVENTION + "; score_threshold: float32 [1], candidates with score > "
                   "threshold are kept"),
        "outputs": ("boxes [N,4] xmin,ymin,xmax,ymax px; keypoints [N,6,2] px (right eye, left eye, "
                    "nose tip, mouth centre, right tragion, left tragion; subject's right/left); "
                    "scores [N] descending; rois [N,2,3] affine image px -> 192x192 landmarker crop px "
                    "(de-rotated by the eye line, side 1.5x the long box side)"),
        "input_size": str(cfg.input_size),
        "nms_iou": str(NMS_IOU),
        "max_detections": str(MAX_DETECTIONS),
        "source_file": MODEL_FILES[cfg.key],
        "source_sha256": MODEL_SHA256[cfg.key],
    }


def _landmarker_meta(attention: bool) -> dict:
    n = NUM_REFINED if attention else NUM_LANDMARKS
    key = "landmarker_attention" if attention else "landmarker"
    what = ("MediaPipe Face Mesh with attention (face_landmark_with_attention), 478 3D landmarks: the 468 of "
            "the Face Mesh with eyes and lips refined by the attention heads, then 10 iris points, as "
            "MediaPipe's refine_landmarks=True (LandmarksRefinementCalculator; iris z = mean z of the eye "
            "contour)" if attention else "MediaPipe Face Mesh, 468 3D landmarks")
    meta = {
        "name": "landmarker",
        "description": (f"{what}, 192x192 input. Bilinear ROI warp "
                        "(border replicate), [0,1] normalisation and un-warping to image px are inside "
                        "the graph."),
        "inputs": (IMAGE_CONVENTION + "; rois: float32 [N,2,3] affine image px -> 192x192 crop px, "
                   "N >= 1 (as produced by the detector)"),
        "outputs": (f"landmarks [N,{n},3] image px (z: MediaPipe relative depth in the same pixel scale, "
                    "smaller = closer); presence [N] face probability 0..1; landmark_rois [N,2,3] the ROI "
                    "the landmarks imply (MediaPipe's landmarks-to-ROI: box of all landmarks x1.5, square, "
                    "rotated by the eye corners 33->263), for a re-crop; roll_offset [N] degrees between "
                    "the given ROI's rotation and the landmarks' eye line; in_image [N] fraction of the "
                    "landmarks inside the image"),
        "num_landmarks": str(n),
        "input_size": "192",
        "source_file": MODEL_FILES[key],
        "source_sha256": MODEL_SHA256[key],
    }
    if attention:
        # [start, end) of each iris: centre, then the right, top, left, bottom edge (MediaPipe's order);
        # the subject's right eye (around points 33-133) first
        meta["iris_ranges"] = json.dumps({"right": list(IRIS_RANGES[0]), "left": list(IRIS_RANGES[1])})
    return meta


def _fix_output_dims(model: onnx.ModelProto, dims: dict) -> None:
    """Write the contract's fixed output dims (the tracer leaves them symbolic after NMS)."""
    for out in model.graph.output:
        shape = out.type.tensor_type.shape
        for d, v in zip(shape.dim, dims[out.name]):
            if isinstance(v, int):
                d.ClearField("dim_param")
                d.dim_value = v
            else:
                d.ClearField("dim_value")
                d.dim_param = v


def _add_metadata(model: onnx.ModelProto, key: str, meta: dict) -> None:
    meta = dict(meta)
    meta.update(version=VERSION, license=LICENSE, credit=CREDIT, source=SOURCE,
                model_card=MODEL_CARDS[key],
                model_cards=json.dumps(MODEL_CARDS))
    del model.metadata_props[:]
    for k, v in meta.items():
        e = model.metadata_props.add()
        e.key, e.value = k, v
    model.producer_name = "cranio_export"
    model.doc_string = meta["description"]


def _sample_image(h: int = 240, w: int = 320) -> torch.Tensor:
    g = np.random.default_rng(0)
    return torch.from_numpy(g.integers(0, 256, (h, w, 3), dtype=np.uint8))


def _export(module: torch.nn.Module, args: tuple, input_names, output_names, dynamic_axes) -> onnx.ModelProto:
    buf = io.BytesIO()
    with torch.no_grad():
        torch.onnx.export(module, args, buf, dynamo=False, opset_version=OPSET,
                          input_names=input_names, output_names=output_names,
                          dynamic_axes=dynamic_axes, do_constant_folding=True)
    return fold_pads_into_convs(prelu_as_relu_min(onnx.load_from_string(buf.getvalue())))


def fold_pads_into_convs(model: onnx.ModelProto) -> onnx.ModelProto:
    """Each zero Pad (spatial axes only) whose one consumer is a Conv becomes that Conv's own ``pads``
    (TFLite's SAME padding arrives as an explicit Pad; the padded values are zeros either way, and
    ONNX Runtime's outputs stay bitwise the same, tests/test_vision_onnx.py): 17-43 Pad nodes and their
    constant pads subgraphs less per graph, ~10 % of the landmarker and detectors' time (issue #13).
    The pads are computed by constant subgraphs in the torch export; they are evaluated once here."""
    import collections

    import onnxruntime as ort

    g = model.graph
    readers = collections.defaultdict(list)
    for n in g.node:
        for i in n.input:
            readers[i].append(n)

    def zero_constant_pad(n) -> bool:
        mode = next((a.s for a in n.attribute if a.name == "mode"), b"constant")
        return mode == b"constant" and (len(n.input) < 3 or not n.input[2])

    cands = [n for n in g.node if n.op_type == "Pad" and zero_constant_pad(n) and len(readers[n.output[0]]) == 1
             and readers[n.output[0]][0].op_type == "Conv"]
    if not cands:
        return model
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    names = sorted({n.input[1] for n in cands})
    for name in names:
        probe.graph.output.append(onnx.helper.make_tensor_value_info(name, onnx.TensorProto.INT64, None))
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sess = ort.InferenceSession(probe.SerializeToString(), so, providers=["CPUExecutionProvider"])
    feeds = {"image": _sample_image(100, 130).numpy(), "rois": np.array([[[1.0, 0, 0], [0, 1.0, 0]]], np.float32),
             "score_threshold": np.array([0.5], np.float32)}
    for i in g.input:  # other inputs (tests): zeros of the static shape
        if i.name not in feeds or feeds[i.name].dtype != onnx.helper.tensor_dtype_to_np_dtype(i.type.tensor_type.elem_type):
            dims = [d.dim_value or 1 for d in i.type.tensor_type.shape.dim]
            feeds[i.name] = np.zeros(dims, onnx.helper.tensor_dtype_to_np_dtype(i.type.tensor_type.elem_type))
    pads = dict(zip(names, sess.run(names, {i.name: feeds[i.name] for i in sess.get_inputs()})))
    dropped = set()
    for n in cands:
        p = [int(v) for v in pads[n.input[1]].reshape(-1)]
        conv = readers[n.output[0]][0]
        attrs = {a.name: a for a in conv.attribute}
        if len(p) != 8 or any(p[i] for i in (0, 1, 4, 5)) or min(p) < 0 or \
                attrs.get("auto_pad") is not None and attrs["auto_pad"].s not in (b"", b"NOTSET"):
            continue
        old = list(attrs["pads"].ints) if "pads" in attrs else [0, 0, 0, 0]
        if "pads" in attrs:
            conv.attribute.remove(attrs["pads"])
        conv.attribute.append(onnx.helper.make_attribute("pads", [old[0] + p[2], old[1] + p[3], old[2] + p[6],
                                                                  old[3] + p[7]]))
        conv.input[0] = n.input[0]
        dropped.add(n.name)
    keep = [n for n in g.node if n.name not in dropped]
    outputs = {o.name for o in g.output}
    while True:  # drop what only fed the folded Pads (their constant pads subgraphs)
        used = {i for n in keep for i in n.input} | outputs
        live = [n for n in keep if any(o in used for o in n.output)]
        if len(live) == len(keep):
            break
        keep = live
    del g.node[:]
    g.node.extend(keep)
    return model


def prelu_as_relu_min(model: onnx.ModelProto) -> onnx.ModelProto:
    """Every PRelu(x, slope) as Relu(x) + slope * Min(x, 0), bit for bit the same values (x < 0:
    0 + slope*x; x >= 0: x + slope*0 = x, exactly), in ONNX Runtime 1.6 ms less of the landmarker's
    8.2 (its PRelu kernel broadcasts the per-channel slope element by element; issue #13). The
    landmarker's slopes are not all in [0, 1] (-1.6 .. 1.4), so the shorter Max(x, slope*x) does not apply."""
    g = model.graph
    if not any(n.op_type == "PRelu" for n in g.node):
        return model
    zero = "prelu_zero"
    g.initializer.append(onnx.numpy_helper.from_array(np.zeros((), np.float32), zero))
    nodes = []
    for k, n in enumerate(g.node):
        if n.op_type != "PRelu":
            nodes.append(n)
            continue
        x, slope = n.input
        p = f"{n.name or 'PRelu'}_{k}/"
        nodes += [onnx.helper.make_node("Relu", [x], [p + "pos"], name=p + "Relu"),
                  onnx.helper.make_node("Min", [x, zero], [p + "neg"], name=p + "Min"),
                  onnx.helper.make_node("Mul", [p + "neg", slope], [p + "scaled"], name=p + "Mul"),
                  onnx.helper.make_node("Add", [p + "pos", p + "scaled"], list(n.output), name=p + "Add")]
    del g.node[:]
    g.node.extend(nodes)
    return model


def export_detector(cfg, path: Path) -> Path:
    det = FaceDetector(cfg).eval()
    model = _export(det, (_sample_image(), torch.tensor([0.5])), ["image", "score_threshold"],
                    ["boxes", "keypoints", "scores", "rois"],
                    {"image": {0: "H", 1: "W"}, "boxes": {0: "N"}, "keypoints": {0: "N"},
                     "scores": {0: "N"}, "rois": {0: "N"}})
    _fix_output_dims(model, {"boxes": ["N", 4], "keypoints": ["N", 6, 2], "scores": ["N"],
                             "rois": ["N", 2, 3]})
    _add_metadata(model, cfg.key, _detector_meta(cfg))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def export_landmarker(path: Path, attention: bool = False) -> Path:
    """The landmarker graph; attention=True: the 478-point attention mesh (MediaPipe's refined landmarks)."""
    lmk = FaceLandmarker(attention=attention).eval()
    rois = torch.tensor([[[1.2, 0.1, -100.0], [-0.1, 1.2, -40.0]],
                         [[0.9, 0.0, -20.0], [0.0, 0.9, -10.0]]])
    outs = ["landmarks", "presence", "landmark_rois", "roll_offset", "in_image"]
    model = _export(lmk, (_sample_image(), rois), ["image", "rois"], outs,
                    {"image": {0: "H", 1: "W"}, "rois": {0: "N"}, **{o: {0: "N"} for o in outs}})
    _fix_output_dims(model, {"landmarks": ["N", lmk.num_landmarks, 3], "presence": ["N"],
                             "landmark_rois": ["N", 2, 3], "roll_offset": ["N"], "in_image": ["N"]})
    _add_metadata(model, "landmarker", _landmarker_meta(attention))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def ort_session(path: Path, threads: int = 1):
    """An onnxruntime session with the contract's settings."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def verify(paths: dict[str, Path]) -> None:
    """Load every export in onnxruntime (ORT_ENABLE_ALL) and run it once, including N = 0."""
    img = _sample_image(100, 130).numpy()
    for key in ("detector", "detector_full"):
        s = ort_session(paths[key])
        out = s.run(None, {"image": img, "score_threshold": np.array([2.0], np.float32)})
        if out[0].shape != (0, 4) or out[3].shape != (0, 2, 3):
            raise RuntimeError(f"{paths[key]}: expected zero detections above threshold 2, got {out[0].shape}")
    for key in ("landmarker", "landmarker_attention"):
        if key not in paths:
            continue
        s = ort_session(paths[key])
        rois = np.array([[[1.0, 0, 0], [0, 1.0, 0]]], np.float32)
        lm, pr, lr, ro, ii = s.run(None, {"image": img, "rois": rois})
        if lm.shape not in ((1, NUM_LANDMARKS, 3), (1, NUM_REFINED, 3)) or pr.shape != (1,) or lr.shape != (1, 2, 3) or ro.shape != (1,) or ii.shape != (1,):
            raise RuntimeError(f"{paths[key]}: unexpected output shapes {lm.shape} {pr.shape}")


def export_all(out_dir, attention: bool = False) -> dict[str, Path]:
    """Export detector.onnx, detector_full.onnx, landmarker.onnx (face_landmark.tflite's 468 points) and
    landmarker_attention.onnx (the 478-point attention mesh with the iris, the bundle's optional model for
    refine_landmarks) into out_dir. attention=True: landmarker.onnx is the 478-point mesh too (a bundle whose
    default landmarker is the attention mesh; the default bundle keeps 468 as the default: the attention
    mesh finds fewer hard faces, benchmarks/results/vision_attention_mesh.md)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(min(torch.get_num_threads(), 2))
    paths = {
        "detector": export_detector(SHORT_RANGE, out / "detector.onnx"),
        "detector_full": export_detector(FULL_RANGE, out / "detector_full.onnx"),
        "landmarker": export_landmarker(out / "landmarker.onnx", attention),
        "landmarker_attention": export_landmarker(out / "landmarker_attention.onnx", True),
    }
    verify(paths)
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--landmarks", type=int, choices=(NUM_LANDMARKS, NUM_REFINED), default=NUM_LANDMARKS,
                    help="landmarker.onnx: 468 face_landmark.tflite (default) or 478 the attention mesh with "
                         "the iris; landmarker_attention.onnx is always the 478-point mesh")
    a = ap.parse_args(argv)
    for k, p in export_all(a.out, a.landmarks == NUM_REFINED).items():
        print(f"{k}: {p} ({p.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
