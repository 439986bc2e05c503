"""ONNX Runtime sessions with the contract's settings, checked against the bundle manifest."""
from __future__ import annotations

import hashlib
import numbers
import os
import platform
import tempfile
import warnings
from pathlib import Path
from typing import Any, Dict, Optional

import onnxruntime as ort

from .bundle import Bundle, check_session_io
from .errors import BundleError, OptionsError
from .fsio import read_regular_file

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


def open_session(bundle: Bundle, key: str, num_threads: int = 1, cache: Optional["SessionCache"] = None) -> Any:
    """Create the session for model ``key`` from the bundle's verified bytes and check its I/O.

    With ``cache`` (PredictorOptions.session_cache_dir), a valid cached optimised graph of the model is
    opened instead (ORT_DISABLE_ALL: the optimiser already ran), and a miss writes one."""
    spec = bundle.models.get(key)
    if spec is None:
        raise BundleError(f"{bundle.source}: bundle has no model {key!r} (has {sorted(bundle.models)})")
    if cache is not None:
        sess = cache.open_cached(bundle, key, num_threads)
        if sess is not None:
            return sess
    so = session_options(num_threads, key in _REUSE_BUFFERS)
    entry = cache.begin_write(bundle, key, num_threads) if cache is not None else None
    if entry is not None:
        so.optimized_model_filepath = str(entry.tmp)
    try:
        try:
            sess = ort.InferenceSession(bundle.model_bytes(key), sess_options=so, providers=["CPUExecutionProvider"])
        except Exception as e:  # ORT raises its own exception types (InvalidProtobuf, Fail, ...)
            raise BundleError(f"{spec.file}: ONNX Runtime cannot load model {key!r}: {e}") from None
        check_session_io(spec, sess)
    except BaseException:
        if entry is not None:
            entry.discard()
        raise
    if entry is not None:
        cache.finish_write(entry)
    return sess


# -- the session cache (PredictorOptions.session_cache_dir; docs/session_cache.md) --------------------
# ONNX Runtime's graph optimiser is about half of opening a session. With a cache directory, each model's
# ORT_ENABLE_ALL-optimised graph is saved there (SessionOptions.optimized_model_filepath) and later opened
# at ORT_DISABLE_ALL: the same graph, so bitwise the same outputs. That graph holds this CPU's layout
# transforms (NCHWc blocks differ between AVX2, AVX-512 and ARM), so it is a per-machine cache keyed on
# everything that shapes it, never part of a bundle. The C++ runtime (cpp_runtime/src/session_cache.cc)
# computes the same keys and file names: both runtimes share one directory.

#: version of the key text below; bump it when the key or the file layout changes
CACHE_FORMAT = "cranio-session-cache 1"

#: /proc/cpuinfo feature flags (x86 "flags", ARM "Features") that ONNX Runtime's kernels (MLAS) dispatch
#: on or that change its layout transforms; the CPU part of the key is the machine plus those present.
#: The same list is in cpp_runtime/src/session_cache.cc.
CPU_FLAGS = (
    # x86
    "pni", "ssse3", "sse4_1", "sse4_2", "avx", "avx2", "fma", "f16c", "bmi2",
    "avx512f", "avx512dq", "avx512cd", "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16", "avx512_fp16",
    "avx512vbmi", "avx_vnni", "avx_vnni_int8", "amx_tile", "amx_int8", "amx_bf16", "amx_fp16",
    # ARM
    "fp", "asimd", "asimdhp", "fphp", "asimddp", "asimdfhm", "asimdrdm", "i8mm", "bf16", "sve", "sve2", "sme",
)

#: the CLIs' default cache directory: this variable ("" = off), else the XDG user cache
CACHE_ENV = "CRANIO_SESSION_CACHE"


def default_cache_dir(environ: Optional[Dict[str, str]] = None) -> Optional[Path]:
    """Where ``cranio predict`` keeps the session cache unless told otherwise (the library's own default
    is off): ``$CRANIO_SESSION_CACHE`` ("" = off), else ``$XDG_CACHE_HOME/cranio/sessions`` (an absolute
    XDG_CACHE_HOME, as the XDG spec says), else ``~/.cache/cranio/sessions``. The per-user default is
    created here (mode 0700); where it cannot be (no home, a read-only one) the result is None and the
    sessions open without a cache, silently: the user asked for nothing. The same rule is in cranio-cli."""
    env = os.environ if environ is None else environ
    if CACHE_ENV in env:
        return Path(env[CACHE_ENV]) if env[CACHE_ENV] else None  # explicit: problems warn as for any directory
    xdg = env.get("XDG_CACHE_HOME", "")
    if os.path.isabs(xdg):
        base = Path(xdg)
    else:
        home = env.get("HOME", "")
        if not os.path.isabs(home):
            return None
        base = Path(home) / ".cache"
    d = base / "cranio" / "sessions"
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError:
        return None
    return d if d.is_dir() and os.access(d, os.W_OK | os.X_OK) else None


#: a cached graph larger than this is not read (a real one is about the model's size; the default
#: bundle's largest is 4.5 MB)
MAX_CACHED_BYTES = 1 << 30


def cpuinfo_fields(cpuinfo: str = "/proc/cpuinfo") -> Optional[Dict[str, str]]:
    """The first value of every ``key : value`` line of /proc/cpuinfo (so the first processor's), or None
    where the file is not there (not Linux / Android)."""
    try:
        with open(cpuinfo, "r", encoding="ascii", errors="replace") as f:
            text = f.read(1 << 20)
    except OSError:
        return None
    fields: Dict[str, str] = {}
    for line in text.splitlines():
        name, sep, value = line.partition(":")
        if sep:
            fields.setdefault(name.strip(), value.strip())
    return fields


def cpu_signature(cpuinfo: str = "/proc/cpuinfo") -> Optional[str]:
    """``"<machine>:<flag>,<flag>,..."`` from the first processor's feature flags (x86 "flags", ARM
    "Features"), or None where there are none (not Linux / Android: the cache is then off)."""
    fields = cpuinfo_fields(cpuinfo) or {}
    flags = fields.get("flags", fields.get("Features"))
    if flags is None:
        return None
    have = set(flags.split())
    return platform.machine() + ":" + ",".join(sorted(f for f in CPU_FLAGS if f in have))


def is_ort_format(blob: bytes) -> bool:
    """An ORT-format (flatbuffer) model, already optimised: ONNX Runtime cannot save it as ONNX."""
    return len(blob) >= 8 and blob[4:8] == b"ORTM"


def cache_key_text(model_sha256: str, ort_version: str, num_threads: int, cpu: str) -> str:
    """What the key hashes: the model's bytes, ONNX Runtime, the session options that shape the optimised
    graph (the level; the thread count, conservatively), and the CPU. The C++ runtime writes the same."""
    return (f"{CACHE_FORMAT}\nmodel_sha256 {model_sha256}\nonnxruntime {ort_version}\n"
            f"graph_optimization_level all\nintra_op_num_threads {int(num_threads)}\ncpu {cpu}\n")


class _Entry:
    def __init__(self, key: str, final: Path, sidecar: Path, tmp: Path):
        self.key, self.final, self.sidecar, self.tmp = key, final, sidecar, tmp

    def discard(self) -> None:
        try:
            os.unlink(self.tmp)
        except OSError:
            pass


class _BadEntry(Exception):
    pass


def _read_entry(path: Path, limit: int) -> Optional[bytes]:
    """A cache file's bytes if it is a regular file (not a symlink) of at most ``limit`` bytes, else None."""
    try:
        return read_regular_file(path, limit, _BadEntry, follow_symlinks=False)
    except _BadEntry:
        return None


class SessionCache:
    """A directory of ONNX Runtime's optimised graphs: ``<dir>/<model>-<key16>.onnx`` plus
    ``<model>-<key16>.onnx.sha256`` (sha256sum format) holding that file's SHA-256. A missing, truncated,
    corrupt or tampered file is ignored and rewritten; a directory that cannot be written gives one
    warning and the sessions open as without the cache. Never an error to the caller."""

    def __init__(self, directory: "os.PathLike[str] | str"):
        self.directory = Path(os.fspath(directory))
        self.cpu = cpu_signature()
        self.writable = True  # False after the one warning: nothing more is written
        #: per model key: "hit", "miss" (written), "rewritten" (a bad entry replaced), "off" (not cached)
        self.events: dict = {}
        if self.cpu is None:
            self._warn("this platform has no /proc/cpuinfo feature flags to key the cache on")

    def _warn(self, why: str) -> None:
        if self.writable:
            self.writable = False
            warnings.warn(f"session_cache_dir {str(self.directory)!r}: {why}; sessions open without the cache",
                          RuntimeWarning, stacklevel=2)

    def _names(self, bundle: Bundle, key: str, num_threads: int):
        spec = bundle.models[key]
        text = cache_key_text(bundle.files[spec.file].sha256, ort.__version__, num_threads, self.cpu)
        k16 = hashlib.sha256(text.encode()).hexdigest()[:16]
        final = self.directory / f"{key}-{k16}.onnx"
        return final, final.with_name(final.name + ".sha256"), text

    def _usable(self, bundle: Bundle, key: str) -> bool:
        if self.cpu is None or is_ort_format(bundle.model_bytes(key)):
            self.events[key] = "off"
            return False
        return True

    def open_cached(self, bundle: Bundle, key: str, num_threads: int) -> Any:
        """The session from a valid cached graph, or None (no entry, a bad one, or not cacheable)."""
        if not self._usable(bundle, key):
            return None
        final, sidecar, _ = self._names(bundle, key, num_threads)
        blob = _read_entry(final, MAX_CACHED_BYTES)
        side = _read_entry(sidecar, 4096)
        if os.path.lexists(final):
            self.events[key] = "rewritten"  # unless it checks out below (a symlink, a huge file: never read)
        if blob is None:
            return None
        if side is None or side.decode("ascii", "replace").split()[:1] != [hashlib.sha256(blob).hexdigest()]:
            return None
        so = session_options(num_threads, key in _REUSE_BUFFERS)
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # optimised already
        try:
            sess = ort.InferenceSession(blob, sess_options=so, providers=["CPUExecutionProvider"])
            check_session_io(bundle.models[key], sess)
        except Exception:  # a graph this ONNX Runtime cannot open after all: rewrite it
            return None
        self.events[key] = "hit"
        return sess

    def begin_write(self, bundle: Bundle, key: str, num_threads: int) -> Optional[_Entry]:
        """A temporary file in the directory for ONNX Runtime to save the optimised graph to, or None."""
        if not self.writable or not self._usable(bundle, key):
            return None
        final, sidecar, _ = self._names(bundle, key, num_threads)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{key}-", suffix=".tmp", dir=self.directory)
            os.close(fd)
        except OSError as e:
            self._warn(f"cannot write there ({e.strerror or e})")
            self.events[key] = "off"
            return None
        return _Entry(key, final, sidecar, Path(tmp))

    def finish_write(self, entry: _Entry) -> None:
        """Check what ONNX Runtime wrote, write its checksum, and move both into place (os.replace:
        readers see the old entry or the new one, never half a file)."""
        side_tmp = None
        try:
            blob = _read_entry(entry.tmp, MAX_CACHED_BYTES)
            if not blob:
                raise OSError(0, "ONNX Runtime saved no optimised graph")
            fd, side_tmp = tempfile.mkstemp(prefix=".sha256-", suffix=".tmp", dir=self.directory)
            with os.fdopen(fd, "w", encoding="ascii") as f:
                f.write(f"{hashlib.sha256(blob).hexdigest()}  {entry.final.name}\n")
            os.replace(side_tmp, entry.sidecar)
            side_tmp = None
            os.replace(entry.tmp, entry.final)
            if self.events.get(entry.key) != "rewritten":
                self.events[entry.key] = "miss"
        except OSError as e:
            self._warn(f"cannot write there ({e.strerror or e})")
            self.events[entry.key] = "off"
        finally:
            entry.discard()
            if side_tmp is not None:
                try:
                    os.unlink(side_tmp)
                except OSError:
                    pass
