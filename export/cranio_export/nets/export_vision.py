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
    return optimize_layout(onnx.load_from_string(buf.getvalue()))


def optimize_layout(model: onnx.ModelProto) -> onnx.ModelProto:
    """The graph rewrites the exports get (issue #13), in order: PRelu as NCHWc-friendly depthwise 1x1
    convolutions, SAME pads folded into the Convs, channel counts aligned to ONNX Runtime's NCHWc block,
    channel-padded residuals as Concat, and PRelu as Relu/Min/Mul/Add where the first does not apply.
    With them ONNX Runtime (ORT_ENABLE_ALL, x86 AVX2) runs the whole convolution body of the detector and
    the landmarker in its NCHWc layout, without a reorder between two Convs (benchmarks/results/speed.md,
    "Graph rewrites (session 8)")."""
    model = prelu_as_depthwise(model)
    model = fold_pads_into_convs(model)
    model = align_channels(model)
    model = channel_pads_as_concat(model)
    return prelu_as_relu_min(model)


def _readers(g) -> dict:
    import collections
    readers = collections.defaultdict(list)
    for n in g.node:
        for i in n.input:
            readers[i].append(n)
    return readers


def _initializer(g, name: str):
    """The initializer behind `name`, through the Identity nodes torch inserts for shared constants."""
    inits = {i.name: i for i in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    while name not in inits and name in producer and producer[name].op_type == "Identity":
        name = producer[name].input[0]
    return inits.get(name)


def _fresh_name(g, base: str) -> str:
    names = {i.name for i in g.initializer} | {o for n in g.node for o in n.output} | {i.name for i in g.input}
    k = 0
    while f"{base}_{k}" in names:
        k += 1
    return f"{base}_{k}"


def _add_initializer(g, base: str, value: np.ndarray) -> str:
    name = _fresh_name(g, base)
    g.initializer.append(onnx.numpy_helper.from_array(np.ascontiguousarray(value), name))
    return name


def _prune(model: onnx.ModelProto) -> onnx.ModelProto:
    """Drop nodes and initializers nothing reads any more (e.g. the constant pads subgraphs of folded Pads)."""
    g = model.graph
    keep = list(g.node)
    outputs = {o.name for o in g.output}
    while True:
        used = {i for n in keep for i in n.input} | outputs
        live = [n for n in keep if any(o in used for o in n.output)]
        if len(live) == len(keep):
            break
        keep = live
    del g.node[:]
    g.node.extend(keep)
    if any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS) for n in keep for a in n.attribute):
        return model  # subgraphs may read outer initializers: keep them all
    used = {i for n in keep for i in n.input}
    inits = [i for i in g.initializer if i.name in used]
    del g.initializer[:]
    g.initializer.extend(inits)
    return model


def _zero_pads(model: onnx.ModelProto) -> dict:
    """{id(Pad node): its 8 pads (NCHW begins then ends)} for every zero constant Pad of a 4-D tensor.
    The torch export computes the pads by constant subgraphs; they are evaluated once here (ONNX Runtime,
    no optimisation, on a sample input: they do not depend on it)."""
    import onnxruntime as ort

    g = model.graph

    def zero_constant_pad(n) -> bool:
        mode = next((a.s for a in n.attribute if a.name == "mode"), b"constant")
        return mode == b"constant" and (len(n.input) < 3 or not n.input[2]) and (len(n.input) < 4 or not n.input[3])

    cands = [n for n in g.node if n.op_type == "Pad" and zero_constant_pad(n)]
    if not cands:
        return {}
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    names = sorted({n.input[1] for n in cands})
    for name in names:
        probe.graph.output.append(onnx.helper.make_tensor_value_info(name, onnx.TensorProto.INT64, None))
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.log_severity_level = 3
    sess = ort.InferenceSession(probe.SerializeToString(), so, providers=["CPUExecutionProvider"])
    feeds = {"image": _sample_image(100, 130).numpy(), "rois": np.array([[[1.0, 0, 0], [0, 1.0, 0]]], np.float32),
             "score_threshold": np.array([0.5], np.float32)}
    for i in g.input:  # other inputs (tests): zeros of the static shape
        if i.name not in feeds or feeds[i.name].dtype != onnx.helper.tensor_dtype_to_np_dtype(i.type.tensor_type.elem_type):
            dims = [d.dim_value or 1 for d in i.type.tensor_type.shape.dim]
            feeds[i.name] = np.zeros(dims, onnx.helper.tensor_dtype_to_np_dtype(i.type.tensor_type.elem_type))
    values = dict(zip(names, sess.run(names, {i.name: feeds[i.name] for i in sess.get_inputs()})))
    out = {}
    for n in cands:
        p = [int(v) for v in values[n.input[1]].reshape(-1)]
        if len(p) == 8 and min(p) >= 0:
            out[id(n)] = p
    return out


def fold_pads_into_convs(model: onnx.ModelProto) -> onnx.ModelProto:
    """Each zero Pad (spatial axes only) whose consumers are all Convs becomes those Convs' own ``pads``
    (TFLite's SAME padding arrives as an explicit Pad; the padded values are zeros either way, and
    ONNX Runtime's outputs stay bitwise the same, tests/test_vision_onnx.py): 17-43 Pad nodes and their
    constant pads subgraphs less per graph, ~10 % of the landmarker and detectors' time (issue #13)."""
    g = model.graph
    readers = _readers(g)
    pads = _zero_pads(model)
    dropped = set()
    for n in g.node:
        p = pads.get(id(n))
        convs = readers[n.output[0]]
        if p is None or any(p[i] for i in (0, 1, 4, 5)) or not convs or \
                any(c.op_type != "Conv" or c.input[0] != n.output[0] for c in convs):
            continue
        attrs = [{a.name: a for a in c.attribute} for c in convs]
        if any(a.get("auto_pad") is not None and a["auto_pad"].s not in (b"", b"NOTSET") for a in attrs):
            continue
        for conv, a in zip(convs, attrs):
            old = list(a["pads"].ints) if "pads" in a else [0, 0, 0, 0]
            if "pads" in a:
                conv.attribute.remove(a["pads"])
            conv.attribute.append(onnx.helper.make_attribute("pads", [old[0] + p[2], old[1] + p[3], old[2] + p[6],
                                                                      old[3] + p[7]]))
            conv.input[0] = n.input[0]
        dropped.add(id(n))
    keep = [n for n in g.node if id(n) not in dropped]
    del g.node[:]
    g.node.extend(keep)
    return _prune(model)


def _channel_pad(p) -> int:
    """Channels a Pad appends at the end of axis 1 (and nothing else), or 0."""
    if p is None or any(p[i] for i in (0, 1, 2, 3, 4, 6, 7)):
        return 0
    return p[5]


#: ops that keep a tensor's channels where they are (align_channels widens through them)
_CHANNELWISE = {"Add", "Relu", "MaxPool"}
#: ONNX Runtime's NCHWc block on x86 AVX2 (MlasNchwcGetBlockSize: 8 floats; 16 with AVX-512)
NCHWC_BLOCK = 8


def align_channels(model: onnx.ModelProto, block: int = NCHWC_BLOCK) -> onnx.ModelProto:
    """Zero channels up to a multiple of `block` for every tensor of the convolution body whose channel
    count is not one (BlazeFace's 28, 36, 42): the Conv that makes it gets zero filters (zero bias), the
    Convs that read it zero weight columns, its depthwise Convs zero kernels and a larger group, and the
    channel Pads of its residuals pad to the wider count (or vanish). ONNX Runtime's NCHWc transformer
    refuses Convs whose input channels are not a multiple of its block and falls back to NCHW with a
    reorder on each side; NCHWc pads the channels to the block in memory anyway, so the extra channels
    cost no extra arithmetic there. Values: the zero channels hold exact zeros (0 * x summed; Relu, Add
    and MaxPool keep them 0), the real channels add only exact zeros, so outputs change by the
    convolution's summation order only. Tensors that reach anything but Conv inputs, Add, Relu, MaxPool
    and channel Pads (the heads' outputs) keep their width."""
    g = model.graph
    readers = _readers(g)
    pads = _zero_pads(model)
    chans: dict[str, int] = {}  # real channel counts of the body's tensors
    for n in g.node:  # the export's nodes are in topological order
        w = _initializer(g, n.input[1]) if n.op_type == "Conv" and len(n.input) > 1 else None
        if n.op_type == "Conv" and w is not None and len(w.dims) == 4:
            chans[n.output[0]] = w.dims[0]
        elif n.op_type in _CHANNELWISE and n.input[0] in chans and all(chans.get(i) == chans[n.input[0]] for i in n.input):
            chans[n.output[0]] = chans[n.input[0]]
        elif n.op_type == "Pad" and n.input[0] in chans and _channel_pad(pads.get(id(n))):
            chans[n.output[0]] = chans[n.input[0]] + _channel_pad(pads[id(n)])
    parent = {t: t for t in chans}  # tensors tied by a channel-wise op share one width

    def find(t):
        while parent[t] != t:
            parent[t] = parent[parent[t]]
            t = parent[t]
        return t

    def depthwise(n) -> bool:
        w = _initializer(g, n.input[1])
        group = next((a.i for a in n.attribute if a.name == "group"), 1)
        return w is not None and group > 1 and w.dims[1] == 1 and group == w.dims[0]

    for n in g.node:  # a depthwise Conv is channel-wise too: its input and output share the width
        if (n.op_type in _CHANNELWISE or n.op_type == "Conv" and depthwise(n)) and n.output[0] in chans:
            for i in n.input[:1] if n.op_type == "Conv" else n.input:
                if i in chans:
                    parent[find(i)] = find(n.output[0])
    graph_outputs = {o.name for o in g.output}

    def widenable(t) -> bool:
        if t in graph_outputs:
            return False
        for r in readers[t]:
            if r.op_type == "Conv" and r.input[0] == t and _initializer(g, r.input[1]) is not None:
                continue
            if r.output[0] in chans and (r.op_type in _CHANNELWISE or r.op_type == "Pad"):
                continue
            return False
        return True

    groups: dict[str, list] = {}
    for t in chans:
        groups.setdefault(find(t), []).append(t)
    width = {}
    for members in groups.values():
        c = chans[members[0]]
        wide = c % block and all(chans[t] == c and widenable(t) for t in members)
        for t in members:
            width[t] = -(-c // block) * block if wide else chans[t]
    if all(width[t] == c for t, c in chans.items()):
        return model
    for n in g.node:  # a channel Pad that would have to shrink: leave the graph as it is
        if n.op_type == "Pad" and n.output[0] in width and width[n.output[0]] < width[n.input[0]]:
            return model
    dropped = set()
    for n in g.node:
        if n.op_type == "Conv" and (n.output[0] in width or n.input[0] in width):
            w = onnx.numpy_helper.to_array(_initializer(g, n.input[1]))
            attrs = {a.name: a for a in n.attribute}
            group = attrs["group"].i if "group" in attrs else 1
            cout = w.shape[0]
            cout_w = width.get(n.output[0], cout)
            if group > 1:  # depthwise: one kernel per channel
                if not (group == cout and w.shape[1] == 1 and width.get(n.input[0], cout) == cout_w):
                    raise ValueError(f"{n.name}: grouped Conv that is not depthwise in the channel alignment")  # not reached: tied above
                wide = np.zeros((cout_w,) + w.shape[1:], np.float32)
                wide[:cout] = w
                n.attribute.remove(attrs["group"])
                n.attribute.append(onnx.helper.make_attribute("group", cout_w))
            else:
                cin = w.shape[1]
                wide = np.zeros((cout_w, width.get(n.input[0], cin)) + w.shape[2:], np.float32)
                wide[:cout, :cin] = w
            if wide.shape != w.shape:
                n.input[1] = _add_initializer(g, n.input[1] + "_aligned", wide)
                if cout_w != cout and len(n.input) > 2 and n.input[2]:
                    bias = np.zeros(cout_w, np.float32)
                    bias[:cout] = onnx.numpy_helper.to_array(_initializer(g, n.input[2]))
                    n.input[2] = _add_initializer(g, n.input[2] + "_aligned", bias)
        elif n.op_type == "Pad" and n.output[0] in width:
            extra = width[n.output[0]] - width[n.input[0]]
            if extra == 0:
                dropped.add(id(n))
                for r in readers[n.output[0]]:
                    r.input[:] = [n.input[0] if i == n.output[0] else i for i in r.input]
            elif extra != _channel_pad(pads[id(n)]):
                n.input[1] = _add_initializer(g, (n.name or "Pad") + "_pads_aligned",
                                              np.array([0, 0, 0, 0, 0, extra, 0, 0], np.int64))
    keep = [n for n in g.node if id(n) not in dropped]
    del g.node[:]
    g.node.extend(keep)
    return _prune(model)


def channel_pads_as_concat(model: onnx.ModelProto) -> onnx.ModelProto:
    """A block whose residual is zero-padded in channels, Add(Conv(d), Pad(r)), becomes
    Concat(Add(Conv_lo(d), r), Conv_hi(d)): the Conv split at the residual's channel count (the same
    filters, so the same values; x + 0 = x for the padded channels); a Relu after the Add moves into both
    halves (Relu commutes with Concat). ONNX Runtime has no NCHWc Pad but an NCHWc Concat (for channel
    counts that are multiples of its block: align_channels first), and it fuses each half's Add and Relu
    into its Conv."""
    g = model.graph
    readers = _readers(g)
    producer = {o: n for n in g.node for o in n.output}
    pads = _zero_pads(model)
    replace: dict[int, list] = {}  # by node identity: exported nodes have names, hand-made ones may not
    dropped = set()
    for k, pn in enumerate([n for n in g.node if n.op_type == "Pad"]):
        extra = _channel_pad(pads.get(id(pn)))
        if not extra or len(readers[pn.output[0]]) != 1 or readers[pn.output[0]][0].op_type != "Add":
            continue
        add = readers[pn.output[0]][0]
        other = add.input[1] if add.input[0] == pn.output[0] else add.input[0]
        conv = producer.get(other)
        w = _initializer(g, conv.input[1]) if conv is not None and conv.op_type == "Conv" else None
        if w is None or len(readers[other]) != 1 or any(a.name == "group" and a.i != 1 for a in conv.attribute):
            continue
        w = onnx.numpy_helper.to_array(w)
        b = onnx.numpy_helper.to_array(_initializer(g, conv.input[2])) if len(conv.input) > 2 and conv.input[2] else None
        cin = w.shape[0] - extra
        after = readers[add.output[0]]
        relu = after[0] if len(after) == 1 and after[0].op_type == "Relu" and add.output[0] not in {o.name for o in g.output} else None
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in conv.attribute}
        new, halves = [], []
        for tag, part in (("lo", slice(0, cin)), ("hi", slice(cin, None))):
            ins = [conv.input[0], _add_initializer(g, f"{conv.name}_w_{tag}", w[part])]
            if b is not None:
                ins.append(_add_initializer(g, f"{conv.name}_b_{tag}", b[part]))
            out = _fresh_name(g, f"{conv.output[0]}_{tag}")
            new.append(onnx.helper.make_node("Conv", ins, [out], name=f"{conv.name or 'Conv'}_{k}_{tag}", **attrs))
            halves.append(out)
        lo_sum = _fresh_name(g, f"{add.output[0]}_lo")
        new.append(onnx.helper.make_node("Add", [halves[0], pn.input[0]] if add.input[0] == other else
                                         [pn.input[0], halves[0]], [lo_sum], name=f"{add.name or 'Add'}_{k}_lo"))
        halves[0] = lo_sum
        if relu is not None:
            for j, h in enumerate(halves):
                r = _fresh_name(g, f"{h}_relu")
                new.append(onnx.helper.make_node("Relu", [h], [r], name=f"{relu.name or 'Relu'}_{k}_{j}"))
                halves[j] = r
            concat_out = relu.output[0]
            dropped.add(id(relu))
        else:
            concat_out = add.output[0]
        new.append(onnx.helper.make_node("Concat", halves, [concat_out], name=f"{add.name or 'Add'}_{k}_concat", axis=1))
        replace[id(add)] = new
        dropped |= {id(conv), id(pn)}
    if not replace:
        return model
    nodes = []
    for n in g.node:
        if id(n) in replace:
            nodes += replace[id(n)]
        elif id(n) not in dropped:
            nodes.append(n)
    del g.node[:]
    g.node.extend(nodes)
    return _prune(model)


def prelu_as_depthwise(model: onnx.ModelProto, block: int = NCHWC_BLOCK) -> onnx.ModelProto:
    """Every per-channel PRelu(x, slope) with a multiple of `block` channels as
    Relu(x) + DepthwiseConv1x1(-slope)(Relu(DepthwiseConv1x1(-1)(x))): ONNX Runtime's NCHWc layout has
    Conv, Relu and Add but no PRelu, Min or per-channel Mul, so the landmarker's 23 PRelus (as
    prelu_as_relu_min writes them) each cost a reorder out of NCHWc and back. Values are PRelu's bit for
    bit: -1 * x is exact; for x >= 0 the sum is x + (-slope) * 0 = x, for x < 0 it is
    0 + (-slope) * (-x) = slope * x rounded once, as PRelu (ORT fuses the Add into the second Conv as its
    sum input, with one FMA)."""
    g = model.graph
    nodes = []
    for k, n in enumerate(g.node):
        t = _initializer(g, n.input[1]) if n.op_type == "PRelu" else None
        s = onnx.numpy_helper.to_array(t).astype(np.float32) if t is not None else None
        if s is None or s.shape != (s.size, 1, 1) or s.size % block:
            nodes.append(n)
            continue
        c = s.size
        x = n.input[0]
        p = f"{n.name or 'PRelu'}_{k}/"
        neg_w = _add_initializer(g, p + "minus_one", -np.ones((c, 1, 1, 1), np.float32))
        slope_w = _add_initializer(g, p + "minus_slope", (-s).reshape(c, 1, 1, 1))
        nodes += [onnx.helper.make_node("Relu", [x], [p + "pos"], name=p + "Relu"),
                  onnx.helper.make_node("Conv", [x, neg_w], [p + "negx"], name=p + "Negate", group=c, kernel_shape=[1, 1]),
                  onnx.helper.make_node("Relu", [p + "negx"], [p + "negpart"], name=p + "NegRelu"),
                  onnx.helper.make_node("Conv", [p + "negpart", slope_w], [p + "scaled"], name=p + "Slope", group=c,
                                        kernel_shape=[1, 1]),
                  onnx.helper.make_node("Add", [p + "pos", p + "scaled"], list(n.output), name=p + "Add")]
    del g.node[:]
    g.node.extend(nodes)
    return _prune(model)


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
