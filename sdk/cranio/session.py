"""ONNX Runtime sessions with the contract's settings, checked against the bundle manifest."""
from __future__ import annotations

import numbers
from typing import Any

import onnxruntime as ort

from .bundle import Bundle, check_session_io
from .errors import BundleError, OptionsError

#: more intra-op threads than this is refused (ONNX Runtime would try to start every one of them)
MAX_THREADS = 256


#: image models whose large activations benefit from ORT's buffer reuse; the other models move
#: N x 468 x 3-sized tensors, where reuse saves nothing, and ORT's reuse planner is superlinear in the
#: node count: the default bundle's learned face_fit opens in 942 ms with it, 210 ms without (the
#: closed-form graph, 8343 nodes: 22-40 s vs 2.6 s).
_REUSE_BUFFERS = {"detector", "detector_full", "landmarker"}


def session_options(num_threads: int, reuse_buffers: bool = True) -> ort.SessionOptions:
    # Contract: ORT_ENABLE_ALL, CPU provider, intra-op threads from options, inter-op 1.
    if isinstance(num_threads, bool) or not isinstance(num_threads, numbers.Integral) or not 1 <= num_threads <= MAX_THREADS:
        raise OptionsError(f"num_threads must be an integer between 1 and {MAX_THREADS}, got {num_threads!r}")
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = int(num_threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.log_severity_level = 3  # errors only; warnings about unused initialisers are noise for users
    # Worker threads block instead of busy-waiting between ops. Numerics are unchanged; on shared or
    # oversubscribed CPUs (and phones, for battery) spinning made 2 threads 3x slower than 1 in our runs.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.enable_mem_reuse = reuse_buffers  # allocation only: outputs are bitwise the same either way
    return so


def open_session(bundle: Bundle, key: str, num_threads: int = 1) -> Any:
    """Create the session for model ``key`` from the bundle's verified bytes and check its I/O."""
    spec = bundle.models.get(key)
    if spec is None:
        raise BundleError(f"{bundle.source}: bundle has no model {key!r} (has {sorted(bundle.models)})")
    try:
        sess = ort.InferenceSession(bundle.model_bytes(key), sess_options=session_options(num_threads, key in _REUSE_BUFFERS),
                                    providers=["CPUExecutionProvider"])
    except Exception as e:  # ORT raises its own exception types (InvalidProtobuf, Fail, ...)
        raise BundleError(f"{spec.file}: ONNX Runtime cannot load model {key!r}: {e}") from None
    check_session_io(spec, sess)
    return sess
