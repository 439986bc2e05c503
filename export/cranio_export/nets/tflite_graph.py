"""A torch module that re-creates a float TFLite network layer by layer.

MediaPipe's BlazeFace and Face Mesh are plain CNNs built from a handful of TFLite ops
(CONV_2D, DEPTHWISE_CONV_2D, PRELU/RELU, ADD, MAX_POOL_2D, PAD for channel padding,
RESIZE_BILINEAR, RESHAPE, CONCATENATION; the attention mesh adds MUL, STRIDED_SLICE and
three MediaPipe custom ops, see `mediapipe_ops`). Each op becomes an ordinary torch layer
(nn.Conv2d with the tflite weights, F.prelu, ...) wired in the file's order, so the
architecture is exactly the one Google shipped and no layer list is re-typed by hand.
Activations are kept NCHW inside; TFLite's NHWC semantics are honoured where they
matter (padding, reshape, concatenation axes, bilinear resize, output layout).
"""
from __future__ import annotations

import math
import re

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import mediapipe_ops
from .tflite_weights import TfliteGraph

_NHWC_TO_NCHW_AXIS = {0: 0, 1: 2, 2: 3, 3: 1, -1: 1, -2: 3, -3: 2, -4: 0}


def _same_pad(size: int, k: int, s: int, d: int) -> tuple[int, int]:
    """TensorFlow SAME padding: extra row/column goes after (bottom/right)."""
    eff = (k - 1) * d + 1
    out = math.ceil(size / s)
    total = max((out - 1) * s + eff - size, 0)
    return total // 2, total - total // 2


def _act(x: torch.Tensor, name: str) -> torch.Tensor:
    if name == "NONE":
        return x
    if name == "RELU":
        return F.relu(x)
    if name == "RELU6":
        return F.hardtanh(x, 0.0, 6.0)
    raise NotImplementedError(f"fused activation {name}")


def _resize_tables(n_in: int, n_out: int, align: bool, half: bool):
    """TFLite reference ResizeBilinear index/weight tables along one axis."""
    if align and n_out > 1:
        scale = (n_in - 1) / (n_out - 1)
    else:
        scale = n_in / n_out
    dst = np.arange(n_out, dtype=np.float64)
    src = (dst + 0.5) * scale - 0.5 if half else dst * scale
    fl = np.floor(src)
    lo = np.clip(fl, 0, n_in - 1).astype(np.int64)
    hi = np.clip(np.ceil(src), 0, n_in - 1).astype(np.int64)
    w = (src - fl).astype(np.float32)
    return lo, hi, w


class TfliteGraphNet(nn.Module):
    """Executes the operator list of a parsed TFLite graph with torch layers.

    forward(x) takes NHWC float input (as the tflite model does) and returns the graph
    outputs in TFLite layout (NHWC for 4-D tensors)."""

    def __init__(self, graph: TfliteGraph):
        super().__init__()
        self.input_index = graph.inputs[0]
        self.output_indices = list(graph.outputs)
        self.input_shape = graph.tensors[self.input_index].shape
        self.layers = nn.ModuleDict()
        self.steps: list[tuple] = []
        shapes = {t.index: t.shape for t in graph.tensors}
        for n, op in enumerate(graph.operators):
            o = op.options
            key = f"{n:03d}_" + re.sub(r"[^0-9A-Za-z_]", "_", graph.tensors[op.outputs[0]].name)[:40]
            ins, out = op.inputs, op.outputs[0]
            if op.op in ("CONV_2D", "DEPTHWISE_CONV_2D"):
                w = graph.const(ins[1])
                b = graph.const(ins[2]) if len(ins) > 2 and ins[2] >= 0 else None
                _, h, wd, cin = shapes[ins[0]]
                if op.op == "CONV_2D":
                    cout, kh, kw, _ = w.shape
                    conv = nn.Conv2d(cin, cout, (kh, kw), o["stride"], 0, o["dilation"], bias=b is not None)
                    conv.weight.data = torch.from_numpy(np.ascontiguousarray(w.transpose(0, 3, 1, 2)))
                else:
                    _, kh, kw, cm = w.shape
                    conv = nn.Conv2d(cin, cm, (kh, kw), o["stride"], 0, o["dilation"], groups=cin,
                                     bias=b is not None)
                    conv.weight.data = torch.from_numpy(np.ascontiguousarray(w.transpose(3, 0, 1, 2)))
                if b is not None:
                    conv.bias.data = torch.from_numpy(b.astype(np.float32))
                pad = (0, 0, 0, 0)
                if o["padding"] == "SAME":
                    pt, pb = _same_pad(h, kh, o["stride"][0], o["dilation"][0])
                    pl, pr = _same_pad(wd, kw, o["stride"][1], o["dilation"][1])
                    pad = (pl, pr, pt, pb)
                self.layers[key] = conv
                self.steps.append(("conv", key, ins[0], out, pad, o["activation"]))
            elif op.op == "PRELU":
                a = graph.const(ins[1]).astype(np.float32)
                if a.size != shapes[ins[0]][-1]:
                    raise NotImplementedError(f"PRELU alpha of shape {a.shape} (only per-channel)")
                self.layers[key] = nn.PReLU(a.size)
                self.layers[key].weight.data = torch.from_numpy(a.reshape(-1).copy())
                self.steps.append(("prelu", key, ins[0], out))
            elif op.op == "RELU":
                self.steps.append(("act", "RELU", ins[0], out))
            elif op.op == "ADD":
                self.steps.append(("add", o["activation"], ins[0], ins[1], out))
            elif op.op == "MAX_POOL_2D":
                _, h, wd, _ = shapes[ins[0]]
                kh, kw = o["kernel"]
                pad = (0, 0, 0, 0)
                if o["padding"] == "SAME":
                    pt, pb = _same_pad(h, kh, o["stride"][0], 1)
                    pl, pr = _same_pad(wd, kw, o["stride"][1], 1)
                    pad = (pl, pr, pt, pb)
                self.steps.append(("maxpool", (kh, kw), o["stride"], pad, o["activation"], ins[0], out))
            elif op.op == "PAD":
                p = graph.const(ins[1]).astype(np.int64)  # [[n0,n1],[h0,h1],[w0,w1],[c0,c1]]
                if p[0].any():
                    raise NotImplementedError("PAD along the batch axis")
                self.steps.append(("pad", (int(p[2, 0]), int(p[2, 1]), int(p[1, 0]), int(p[1, 1]),
                                           int(p[3, 0]), int(p[3, 1])), ins[0], out))
            elif op.op == "RESIZE_BILINEAR":
                _, h, wd, _ = shapes[ins[0]]
                _, ho, wo, _ = shapes[out]
                ylo, yhi, wy = _resize_tables(h, ho, o["align_corners"], o["half_pixel_centers"])
                xlo, xhi, wx = _resize_tables(wd, wo, o["align_corners"], o["half_pixel_centers"])
                for nm, arr in (("ylo", ylo), ("yhi", yhi), ("wy", wy), ("xlo", xlo), ("xhi", xhi), ("wx", wx)):
                    self.register_buffer(f"{key}_{nm}", torch.from_numpy(arr), persistent=False)
                self.steps.append(("resize", key, ins[0], out))
            elif op.op == "DEPTH_TO_SPACE":
                _, h, wd, ch = shapes[ins[0]]
                bs = int(o["block_size"])
                self.steps.append(("d2s", (bs, ch // (bs * bs), h, wd), ins[0], out))
            elif op.op == "RESHAPE":
                shape = tuple(shapes[out])
                if shape and shape[0] == 1:
                    shape = (-1,) + shape[1:]  # keep the batch dimension free
                self.steps.append(("reshape", shape, len(shapes[ins[0]]), ins[0], out))
            elif op.op == "CONCATENATION":
                nd = len(shapes[ins[0]])
                axis = o["axis"]
                if nd == 4:
                    axis = _NHWC_TO_NCHW_AXIS[axis]
                self.steps.append(("concat", axis, o["activation"], list(ins), out))
            elif op.op == "MUL":
                # activation x constant (the attention mesh scales landmarks and transform matrices)
                a, b = ins
                if graph.tensors[a].data is not None:
                    a, b = b, a
                c = graph.const(b).astype(np.float32)
                if len(shapes[a]) == 4 and c.size != 1:
                    raise NotImplementedError("MUL of a 4-D activation by a non-scalar constant")
                self.register_buffer(f"{key}_c", torch.from_numpy(c.copy()), persistent=False)
                self.steps.append(("mul", key, o["activation"], a, out))
            elif op.op == "STRIDED_SLICE":
                # only the identity slice occurs (output_mesh_identity); anything else is refused
                begin, end, strides = (graph.const(j).astype(np.int64) for j in ins[1:4])
                if any(o["masks"]) or o["offset"] or begin.any() or (strides != 1).any() or \
                        tuple(end) != tuple(shapes[ins[0]]):
                    raise NotImplementedError(f"{graph.path.name}: STRIDED_SLICE other than the identity")
                self.steps.append(("alias", ins[0], out))
            elif op.op.startswith("CUSTOM:"):
                step = mediapipe_ops.make_step(graph, op, shapes)
                self.layers[key] = step
                self.steps.append(("custom", key, list(ins), out))
            else:
                raise NotImplementedError(f"{graph.path.name}: TFLite op {op.op} not supported")
        self.output_ndims = [len(shapes[i]) for i in self.output_indices]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        env = self.tensors(x)
        outs = []
        for i, nd in zip(self.output_indices, self.output_ndims):
            v = env[i]
            outs.append(v.permute(0, 2, 3, 1) if nd == 4 else v)
        return outs

    def tensors(self, x: torch.Tensor) -> dict[int, torch.Tensor]:
        """Every tensor the graph computes, by tflite tensor index (4-D ones NCHW); the parity tests
        compare intermediate tensors with LiteRT through it."""
        env = {self.input_index: x.permute(0, 3, 1, 2)}
        for s in self.steps:
            kind = s[0]
            if kind == "conv":
                _, key, i, o, pad, act = s
                v = env[i]
                if any(pad):
                    v = F.pad(v, pad)
                env[o] = _act(self.layers[key](v), act)
            elif kind == "prelu":
                env[s[3]] = self.layers[s[1]](env[s[2]])
            elif kind == "act":
                env[s[3]] = _act(env[s[2]], s[1])
            elif kind == "add":
                env[s[4]] = _act(env[s[2]] + env[s[3]], s[1])
            elif kind == "maxpool":
                _, k, st, pad, act, i, o = s
                v = env[i]
                if any(pad):
                    v = F.pad(v, pad, value=float("-inf"))
                env[o] = _act(F.max_pool2d(v, k, st), act)
            elif kind == "pad":
                wl, wr, ht, hb, c0, c1 = s[1]
                env[s[3]] = F.pad(env[s[2]], (wl, wr, ht, hb, c0, c1))
            elif kind == "resize":
                key, i, o = s[1], s[2], s[3]
                v = env[i]
                ylo, yhi, wy = (getattr(self, f"{key}_{n}") for n in ("ylo", "yhi", "wy"))
                xlo, xhi, wx = (getattr(self, f"{key}_{n}") for n in ("xlo", "xhi", "wx"))
                top, bot = v.index_select(2, ylo), v.index_select(2, yhi)
                wy_ = wy.view(1, 1, -1, 1)
                wx_ = wx.view(1, 1, 1, -1)
                tl, tr = top.index_select(3, xlo), top.index_select(3, xhi)
                bl, br = bot.index_select(3, xlo), bot.index_select(3, xhi)
                env[o] = (tl * (1 - wy_) * (1 - wx_) + bl * wy_ * (1 - wx_)
                          + tr * (1 - wy_) * wx_ + br * wy_ * wx_)
            elif kind == "d2s":
                # TFLite DepthToSpace is DCR: input channel (i * bs + j) * C + c -> out (c, h*bs+i, w*bs+j)
                (bs, c, h, w), i, o = s[1], s[2], s[3]
                v = env[i].reshape(-1, bs, bs, c, h, w).permute(0, 3, 4, 1, 5, 2)
                env[o] = v.reshape(-1, c, h * bs, w * bs)
            elif kind == "reshape":
                _, shape, nd_in, i, o = s
                v = env[i]
                if nd_in == 4:
                    v = v.permute(0, 2, 3, 1)  # reshape follows NHWC memory order
                v = v.reshape(shape)
                if len(shape) == 4:
                    v = v.permute(0, 3, 1, 2)
                env[o] = v
            elif kind == "mul":
                _, key, act, i, o = s
                env[o] = _act(env[i] * getattr(self, f"{key}_c"), act)
            elif kind == "alias":
                env[s[2]] = env[s[1]]
            elif kind == "custom":
                _, key, ins, o = s
                env[o] = self.layers[key](*[env[j] for j in ins])
            elif kind == "concat":
                _, axis, act, ins, o = s
                env[o] = _act(torch.cat([env[j] for j in ins], dim=axis), act)
        return env
