"""``cranio batch``: many inputs on worker processes (``--jobs``) or Ray Data (``--ray``), resumable.

Each input goes through the same per-photo path as ``cranio predict`` (``cli._predict_one``: predict,
write the meshes and the JSON through :class:`cranio.fsio.OutputDir`, all or nothing, never over an
input). Each finished input becomes one row, appended at once to ``OUTDIR/.cranio-batch.journal.jsonl``
by the driver; at the end of a run (and on Ctrl-C) the rows of this run's inputs are written as
``OUTDIR/results.parquet`` and ``results.jsonl``, one row per input, and the journal is compacted.

A rerun skips an input only when its row says ok / no-face, the input file has the same size and
mtime, the options and bundle are the same, and every output file it lists still has the recorded size
and SHA-256; anything else (a truncated mesh, a deleted JSON, an input never finished) is done again.
A killed worker loses only the input it held: that input is retried once in a fresh worker, then
recorded as an error. Output base names are kept from earlier rows, so a rerun writes the same files.

The runtime does not need this module's extras: pyarrow (the Parquet table) and tqdm (the progress bar)
come with ``cranio[batch]``, Ray with ``cranio[ray]``, imported only here and in :mod:`cranio.batch_ray`.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import glob
import hashlib
import io
import json
import multiprocessing
import multiprocessing.connection
import os
import re
import signal
import stat
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

from .errors import CranioError, NoFaceInScan, OutputError
from .fsio import OutputDir, display, read_regular_file

TABLE_PARQUET = "results.parquet"
TABLE_JSONL = "results.jsonl"
JOURNAL = ".cranio-batch.journal.jsonl"
LOCK = ".cranio-batch.lock"
#: written into the Parquet file's metadata (and checked before replacing a results table)
TABLE_SCHEMA = "cranio.batch"
TABLE_VERSION = 1
STATUSES = ("ok", "no-face", "unreadable", "error")
DONE = ("ok", "no-face")
LIST_EXTS = {".txt", ".csv", ".parquet"}
#: a photo that kills a fresh worker this many times is recorded as an error instead of retried
MAX_TRIES = 2
_TMP_RE = re.compile(r"\.cranio-[0-9a-f]{16}\.tmp")
#: leftover temporaries of killed workers older than this are removed when a batch starts
STALE_TMP_SECONDS = 600
_ROW_KEYS = ("path", "status", "options")
#: one input to do: (index, table path (valid UTF-8), output base name, the path as the OS spells it)
Task = Tuple[int, str, str, str]
#: thread pools a worker process sizes to its --threads
_POOL_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class BatchUsage(CranioError):
    """A usage problem of ``cranio batch`` (exit 2)."""


def need_extra(modules: Sequence[str], extra: str, what: str) -> None:
    """Fail with one line naming the pip command when an optional dependency is missing."""
    import importlib
    missing = []
    for m in modules:
        try:
            importlib.import_module(m)
        except ImportError:
            missing.append(m)
    if missing:
        raise BatchUsage(f"{what} needs {', '.join(missing)}: pip install \"cranio[{extra}]\"")


def cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


# -- the job every worker runs ----------------------------------------------------------------------

@dataclasses.dataclass
class Job:
    """What a worker needs (picklable: it travels to processes and Ray actors)."""
    out: str
    bundle: Optional[str]
    options: Dict[str, Any]      # PredictorOptions keyword arguments
    outputs: Dict[str, Any]      # the predict arguments _predict_one reads: format, parts, overlay, ...
    units: Any
    protected: List[str]         # normcased paths of inputs inside OUTDIR (never overwritten)
    fingerprint: str             # options + bundle files: a row from other settings is not "done"


class Worker:
    """One bundle load, then any number of inputs (used by local processes and Ray actors alike)."""

    def __init__(self, job: Job):
        from .options import PredictorOptions
        from .predictor import Predictor
        from .cli import _quiet_opencv
        _quiet_opencv()
        try:  # OpenCV's own pool would start one thread per core in every worker
            import cv2
            cv2.setNumThreads(int(job.options.get("num_threads") or 1))
        except (ImportError, AttributeError):
            pass
        self.job = job
        self.predictor = Predictor.from_bundle(job.bundle, options=PredictorOptions(**job.options))
        self.out = OutputDir(job.out, create=False)
        self.args = argparse.Namespace(json=False, **job.outputs)
        self.protected = set(job.protected)
        self.claimed: Dict[str, Path] = {}
        self.id = f"{os.uname().nodename if hasattr(os, 'uname') else ''}:{os.getpid()}"

    def is_input(self, p: Path) -> bool:
        return bool(self.protected) and os.path.normcase(str(p.resolve())) in self.protected

    def run(self, path: str, name: str, key: Optional[str] = None) -> Dict[str, Any]:
        """The table row of one input (``path`` as the file system spells it, ``key`` its table path);
        every failure is a row, never an exception."""
        from .cli import _predict_one
        f = Path(path)
        label = display(f)
        row = new_row(key or display(path), name, self.job.fingerprint)
        row["worker"] = self.id
        t, cpu = time.perf_counter(), time.process_time()
        try:
            st = os.stat(f)
            row["input_bytes"], row["input_mtime_ns"] = st.st_size, st.st_mtime_ns
        except OSError:
            pass
        docs: List[Dict[str, Any]] = []
        try:
            nf = _predict_one(self.predictor, f, name, self.out, self.args, self.is_input, self.claimed,
                              self.job.units, docs=docs)
            row["status"] = "ok" if nf else "no-face"
        except OutputError as e:  # our side: the input was fine
            row["status"], row["message"] = "error", str(e)
        except NoFaceInScan as e:
            row["status"], row["message"] = "no-face", str(e)
        except (CranioError, OSError) as e:  # as cranio predict: bad file, or a model failing on it
            row["status"] = "unreadable"
            row["message"] = str(e) if isinstance(e, CranioError) else f"{label}: {e.strerror or e}"
        except MemoryError:
            row["status"], row["message"] = "error", f"{label}: out of memory"
        except Exception as e:  # a bug: one row saying so, and the batch goes on
            row["status"], row["message"] = "error", f"{label}: internal error ({type(e).__name__}: {e})"
        if docs:
            fill_from_doc(row, docs[0], name, self.out.path)
        row["seconds"] = round(time.perf_counter() - t, 6)
        row["cpu_seconds"] = round(time.process_time() - cpu, 6)  # this worker's CPU: wall minus waiting
        row["finished_at"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")
        return row


def new_row(path: str, name: str, fingerprint: str) -> Dict[str, Any]:
    return {"path": path, "name": name, "status": "error", "message": None, "faces": 0, "score": [], "box": [],
            "skull_coeffs": [], "skull_sd_mm": [], "face_params": [], "outputs": [], "seconds": None, "cpu_seconds": None, "worker": None,
            "input_bytes": None, "input_mtime_ns": None, "finished_at": None, "bundle": None,
            "options": fingerprint}


def _leaves(d: Any) -> Iterable[str]:
    if isinstance(d, str):
        yield d
    elif isinstance(d, dict):
        for v in d.values():
            yield from _leaves(v)


def fill_from_doc(row: Dict[str, Any], doc: Dict[str, Any], name: str, outdir: Path) -> None:
    """Faces, numbers and output files (with size and SHA-256 as written) of one result document."""
    faces = doc.get("faces", [])
    row["faces"] = len(faces)
    row["score"] = [f.get("score") for f in faces]
    row["box"] = [f.get("box") for f in faces]
    row["skull_coeffs"] = [f["skull_coeffs"] for f in faces]
    row["skull_sd_mm"] = [f.get("skull_sd_mm") for f in faces]  # null for bundles without the SD arrays
    row["face_params"] = [f["face_params"] for f in faces]
    row["bundle"] = f"{doc['bundle']['name']} {doc['bundle']['version']}"
    files = [x for f in faces for x in _leaves(f.get("outputs", {}))] + list(_leaves(doc.get("outputs", {})))
    files.append(f"{name}.json")
    row["outputs"] = [file_record(outdir, fn) for fn in dict.fromkeys(files)]


def file_record(outdir: Path, fname: str) -> Dict[str, Any]:
    data = read_regular_file(outdir / fname, error=OutputError)  # read back: what is on disk is recorded
    return {"file": fname, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def outputs_intact(row: Dict[str, Any], outdir: Path) -> bool:
    """Every output the row lists is a regular file with the recorded size and SHA-256."""
    for rec in row.get("outputs") or []:
        fname = rec.get("file")
        if not isinstance(fname, str) or not _plain_name(fname):
            return False
        p = outdir / fname
        try:
            st = os.lstat(p)
        except OSError:
            return False
        if not stat.S_ISREG(st.st_mode) or st.st_size != rec.get("bytes"):
            return False
        try:
            data = read_regular_file(p)
        except CranioError:
            return False
        if hashlib.sha256(data).hexdigest() != rec.get("sha256"):
            return False
    return True


def _plain_name(n: str) -> bool:
    return bool(n) and "/" not in n and os.sep not in n and n not in (".", "..") and "\0" not in n


# -- inputs -----------------------------------------------------------------------------------------

def read_list(p: Path) -> List[str]:
    """The paths named in a .txt (one per line, # comments), .csv (a 'path' column, else the first) or
    .parquet ('path' column) list; relative paths are relative to the list's folder."""
    ext = p.suffix.lower()
    label = display(p)
    if ext == ".parquet":
        need_extra(["pyarrow"], "batch", f"reading {label}")
        import pyarrow.parquet as pq
        try:
            t = pq.read_table(str(p))
        except Exception as e:
            raise BatchUsage(f"{label}: not a readable Parquet file ({e})") from None
        if "path" not in t.column_names:
            raise BatchUsage(f"{label}: has no 'path' column (columns: {', '.join(t.column_names)})")
        entries = [str(v) for v in t.column("path").to_pylist() if v is not None]
    else:
        text = read_regular_file(p, limit=1 << 30, error=BatchUsage).decode("utf-8", "surrogateescape")
        if ext == ".txt":
            entries = [ln.strip() for ln in text.splitlines()]
            entries = [e for e in entries if e and not e.startswith("#")]
        else:
            rows = [r for r in csv.reader(io.StringIO(text)) if r and any(c.strip() for c in r)]
            col = 0
            if rows and "path" in [c.strip().lower() for c in rows[0]]:
                col = [c.strip().lower() for c in rows[0]].index("path")
                rows = rows[1:]
            entries = [r[col].strip() for r in rows if len(r) > col and r[col].strip()]
    base = p.parent
    return [e if os.path.isabs(e) else str(base / e) for e in entries]


def expand_inputs(inputs: Sequence[str]) -> List[Tuple[str, Any, str]]:
    """As ``cranio predict`` (cli._expand), plus glob patterns and list files."""
    from .cli import _expand
    flat: List[str] = []
    bad: List[Tuple[int, str, str]] = []
    for a in inputs:
        p = Path(a)
        if p.suffix.lower() in LIST_EXTS and p.is_file():
            flat.extend(read_list(p))
        elif not os.path.lexists(a) and any(c in a for c in "*?["):
            hits = sorted(glob.glob(a, recursive=True))
            files = [h for h in hits if not os.path.isdir(h)]
            if files:
                flat.extend(files)
            else:
                bad.append((len(flat), display(a), "no file matches this pattern"))
        else:
            flat.append(a)
    items = _expand(flat)
    for _, name, why in bad:
        items.append(("bad", name, why))
    return items


def input_key(p: Path) -> str:
    return os.path.normcase(display(p.resolve()))


# -- the journal and the tables ----------------------------------------------------------------------

def load_rows(outdir: Path) -> Dict[str, Dict[str, Any]]:
    """Rows by input path from the journal (or, without one, results.jsonl): the last row of a path
    wins; a line cut short by a kill is ignored."""
    rows: Dict[str, Dict[str, Any]] = {}
    for fname in (JOURNAL, TABLE_JSONL):
        p = outdir / fname
        if not p.is_file():
            continue
        try:
            text = read_regular_file(p, error=BatchUsage).decode("utf-8", "replace")
        except BatchUsage:
            continue
        for line in text.splitlines():
            try:
                r = json.loads(line)
            except ValueError:
                continue
            if isinstance(r, dict) and all(k in r for k in _ROW_KEYS) and isinstance(r["path"], str):
                rows[r["path"]] = r
        if rows:
            break
    return rows


def _is_our_table(p: Path) -> bool:
    """Is the file at a results-table name one of ours (so it may be replaced)?"""
    if not os.path.lexists(p):
        return True
    if not p.is_file() or p.is_symlink():
        return False
    try:
        with open(p, "rb") as fh:
            head = fh.read(1 << 16)
    except OSError:
        return False
    if p.suffix == ".parquet":
        return head.startswith(b"PAR1") and TABLE_SCHEMA.encode() in _tail(p)
    first = head.split(b"\n", 1)[0]
    if not first.strip():
        return True
    try:
        r = json.loads(first)
    except ValueError:
        return False
    return isinstance(r, dict) and all(k in r for k in _ROW_KEYS)


def _tail(p: Path, n: int = 1 << 16) -> bytes:
    with open(p, "rb") as fh:
        fh.seek(0, os.SEEK_END)
        size = fh.tell()
        fh.seek(max(0, size - n))
        return fh.read()


def _arrow_schema():
    import pyarrow as pa
    f32 = pa.list_(pa.float32())
    params = pa.struct([(k, f32) for k in ("shape", "expression", "jaw", "rotation", "translation", "scale")])
    return pa.schema([
        ("path", pa.string()), ("name", pa.string()), ("status", pa.string()), ("message", pa.string()),
        ("faces", pa.int32()), ("score", f32), ("box", pa.list_(f32)), ("skull_coeffs", pa.list_(f32)),
        ("skull_sd_mm", pa.list_(pa.float64())), ("face_params", pa.list_(params)),
        ("outputs", pa.list_(pa.struct([("file", pa.string()), ("bytes", pa.int64()), ("sha256", pa.string())]))),
        ("seconds", pa.float64()), ("cpu_seconds", pa.float64()), ("worker", pa.string()), ("input_bytes", pa.int64()),
        ("input_mtime_ns", pa.int64()), ("finished_at", pa.string()), ("bundle", pa.string()), ("options", pa.string()),
    ], metadata={TABLE_SCHEMA: str(TABLE_VERSION)})


def parquet_bytes(rows: List[Dict[str, Any]]) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq
    schema = _arrow_schema()
    table = pa.Table.from_pylist([{k: r.get(k) for k in schema.names} for r in rows], schema=schema)
    buf = pa.BufferOutputStream()
    pq.write_table(table, buf, compression="zstd")
    return buf.getvalue().to_pybytes()


def jsonl_bytes(rows: Iterable[Dict[str, Any]]) -> bytes:
    return "".join(json.dumps(r, ensure_ascii=False, allow_nan=False) + "\n" for r in rows).encode("utf-8")


class Journal:
    """Append-only row log: one JSON line per finished input, written (and flushed to the kernel) at once."""

    def __init__(self, out: OutputDir):
        self.out = out
        p = out.path / JOURNAL
        flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        try:
            self.fd = os.open(p, flags, 0o644)
            size = os.fstat(self.fd).st_size
            if size:  # a line cut short by a kill: end it, so the next row starts on its own line
                with open(p, "rb") as fh:
                    fh.seek(size - 1)
                    if fh.read(1) != b"\n":
                        os.write(self.fd, b"\n")
        except OSError as e:
            raise OutputError(f"{display(p)}: cannot be written ({e.strerror or e})") from None
        self.last_sync = time.monotonic()

    def append(self, row: Dict[str, Any]) -> None:
        try:
            os.write(self.fd, jsonl_bytes([row]))
            if time.monotonic() - self.last_sync > 2.0:  # survive a power cut too, without an fsync per photo
                os.fsync(self.fd)
                self.last_sync = time.monotonic()
        except OSError as e:
            raise OutputError(f"{display(self.out.path / JOURNAL)}: cannot be written ({e.strerror or e})") from None

    def close(self) -> None:
        if self.fd is not None:
            try:
                os.fsync(self.fd)
            except OSError:
                pass
            os.close(self.fd)
            self.fd = None


class _Lock:
    """One batch per output folder at a time (two would both write the same names and rows)."""

    def __init__(self, outdir: Path):
        self.fd = None
        try:
            import fcntl
        except ImportError:  # Windows: no advisory lock
            return
        p = outdir / LOCK
        try:
            self.fd = os.open(p, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | os.O_CLOEXEC, 0o644)
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            raise BatchUsage(f"another cranio batch is writing to {display(outdir)}") from None
        except OSError as e:
            raise OutputError(f"{display(p)}: cannot be created ({e.strerror or e})") from None

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _remove_stale_temporaries(outdir: Path) -> None:
    """Temporaries of a worker killed mid-write (fsio names them .cranio-<16 hex>.tmp)."""
    now = time.time()
    try:
        entries = list(os.scandir(outdir))
    except OSError:
        return
    for e in entries:
        if _TMP_RE.fullmatch(e.name):
            try:
                if e.is_file(follow_symlinks=False) and now - e.stat(follow_symlinks=False).st_mtime > STALE_TMP_SECONDS:
                    os.unlink(e.path)
            except OSError:
                pass


# -- progress ---------------------------------------------------------------------------------------

class Progress:
    """tqdm bar on stderr (rate, ETA); problems are always said, above the bar."""

    def __init__(self, total: int, done: int, quiet: bool):
        from tqdm import tqdm
        self.quiet = quiet
        self.bar = tqdm(total=total, initial=done, unit="photo", desc="cranio batch", file=sys.stderr,
                        disable=quiet, dynamic_ncols=True, smoothing=0.05, mininterval=0.5)
        self.counts = {s: 0 for s in STATUSES}

    def row(self, row: Dict[str, Any]) -> None:
        self.counts[row["status"]] = self.counts.get(row["status"], 0) + 1
        if row["status"] not in ("ok",) and row.get("message"):
            self.problem(row["message"])
        self.bar.update(1)
        if not self.quiet:
            self.bar.set_postfix({k: v for k, v in self.counts.items() if v}, refresh=False)

    def problem(self, msg: str) -> None:
        from tqdm import tqdm
        tqdm.write(f"cranio batch: {msg}", file=sys.stderr)

    def close(self) -> None:
        self.bar.close()


# -- local worker processes --------------------------------------------------------------------------

def _process_main(conn: Any, job: Job) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's to handle
    try:
        worker = Worker(job)
    except Exception as e:
        conn.send(("fail", str(e) or type(e).__name__))
        return
    conn.send(("ready", worker.id))
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        idx, key, name, real = task
        conn.send(("row", idx, worker.run(real, name, key)))


@dataclasses.dataclass
class _Proc:
    proc: Any
    conn: Any
    ready: bool = False
    task: Optional[Task] = None


def run_local(job: Job, tasks: List[Task], jobs: int, on_row: Callable[[Dict[str, Any]], None]) -> None:
    """Runs ``tasks`` on ``jobs`` worker processes, one input in flight per worker."""
    ctx = multiprocessing.get_context("spawn")  # no fork of a driver that may hold threads (tqdm, ORT)
    queue = deque(tasks)
    tries: Dict[int, int] = {}
    procs: List[_Proc] = []
    deaths_unready = 0

    def start() -> None:
        a, b = ctx.Pipe()
        p = ctx.Process(target=_process_main, args=(b, job), daemon=True, name="cranio-batch-worker")
        # Born ignoring SIGINT (kept across exec), so a Ctrl-C to the terminal's process group reaches
        # only the driver, even while a worker is still importing.
        try:
            old = signal.signal(signal.SIGINT, signal.SIG_IGN)
        except ValueError:  # not the main thread
            old = None
        # numpy's BLAS starts one thread per core at import unless told otherwise: with N workers on N
        # cores they would fight (Ray sets the same variables for its actors). A user's setting wins.
        saved = {k: os.environ.get(k) for k in _POOL_VARS}
        for k in _POOL_VARS:
            os.environ.setdefault(k, str(job.options.get("num_threads") or 1))
        try:
            p.start()
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
        b.close()
        procs.append(_Proc(p, a))

    for _ in range(max(1, min(jobs, len(tasks)))):
        start()
    try:
        while procs and (queue or any(w.task for w in procs)):
            for w in procs:
                if w.ready and w.task is None and queue:
                    w.task = queue.popleft()
                    try:
                        w.conn.send(w.task)
                    except OSError:
                        pass  # it died: its sentinel says so below
            waitable = [w.conn for w in procs] + [w.proc.sentinel for w in procs]
            ready = set(multiprocessing.connection.wait(waitable))
            for w in list(procs):
                while w.conn in ready or w.conn.poll():
                    ready.discard(w.conn)
                    try:
                        msg = w.conn.recv()
                    except (EOFError, OSError):
                        break
                    if msg[0] == "ready":
                        w.ready = True
                    elif msg[0] == "fail":
                        raise BatchUsage(msg[1])
                    else:
                        w.task = None
                        on_row(msg[2])
                if w.proc.sentinel in ready or not w.proc.is_alive():
                    w.proc.join()
                    procs.remove(w)
                    w.conn.close()
                    code = w.proc.exitcode
                    how = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
                    if not w.ready:
                        deaths_unready += 1
                        if deaths_unready > 2 * jobs:
                            raise CranioError(f"worker processes die while starting ({how})")
                    if w.task is not None:
                        idx, key, name, _ = w.task
                        tries[idx] = tries.get(idx, 0) + 1
                        if tries[idx] < MAX_TRIES:
                            queue.appendleft(w.task)
                        else:
                            row = new_row(key, name, job.fingerprint)
                            row["message"] = (f"{key}: the worker process died while predicting it "
                                              f"({how}), {tries[idx]} times")
                            on_row(row)
                    if queue:
                        start()
    finally:
        for w in procs:
            try:
                w.conn.send(None)
            except OSError:
                pass
        deadline = time.monotonic() + 2.0
        for w in procs:
            w.proc.join(max(0.0, deadline - time.monotonic()))
            if w.proc.is_alive():
                w.proc.kill()  # Ctrl-C: the input it held is lost (its temporaries are removed next run)
                w.proc.join()
            w.conn.close()


# -- the command ------------------------------------------------------------------------------------

def _fingerprint(args: argparse.Namespace, opts: Dict[str, Any], bundle: Any) -> str:
    files = sorted((k, v.sha256) for k, v in bundle.files.items())
    digest = hashlib.sha256(json.dumps(files).encode()).hexdigest()[:16]
    d = {"format": args.format, "parts": bool(args.parts), "overlay": args.overlay_mode if args.overlay else None,
         "render": args.render, "scan_units": args.scan_units, "bundle": f"{bundle.name} {bundle.version} {digest}",
         **{k: v for k, v in opts.items() if k != "num_threads"}}
    return json.dumps(d, sort_keys=True)


def _is_done(row: Optional[Dict[str, Any]], f: Path, fingerprint: str, outdir: Path) -> bool:
    if not row or row.get("status") not in DONE or row.get("options") != fingerprint:
        return False
    try:
        st = os.stat(f)
    except OSError:
        return False
    if st.st_size != row.get("input_bytes") or st.st_mtime_ns != row.get("input_mtime_ns"):
        return False
    return outputs_intact(row, outdir)


def _assign_names(files: List[Path], keys: List[str], rows: Dict[str, Dict[str, Any]]) -> Dict[str, str]:
    """Output base names: an input's earlier name if it had one, otherwise predict's naming, made unique
    against every name in the journal (case-insensitively)."""
    from .cli import _output_names
    fresh = _output_names(files)
    names: Dict[str, str] = {}
    used = set()
    for r in rows.values():
        if isinstance(r.get("name"), str) and _plain_name(r["name"]):
            used.add(r["name"].lower())
    for k in keys:
        r = rows.get(k)
        if r is not None and isinstance(r.get("name"), str) and _plain_name(r["name"]):
            names[k] = r["name"]
    for k, n in zip(keys, fresh):
        if k in names:
            continue
        base, i = n, 1
        while n.lower() in used:
            i += 1
            n = f"{base}-{i}"
        used.add(n.lower())
        names[k] = n
    return names


def run_batch(args: argparse.Namespace) -> int:
    from .bundle import Bundle
    from .cli import EXIT_NO_FACE, EXIT_OK, EXIT_OUTPUT, EXIT_UNREADABLE, MAX_THREADS, _predict_settings, detector_options

    need_extra(["pyarrow", "tqdm"], "batch", "cranio batch")  # fail before any work, not at the table
    if args.ray is not None:
        need_extra(["ray", "ray.data"], "ray", "cranio batch --ray")
    units, views, outdir = _predict_settings(args, BatchUsage)
    for opt in ("jobs", "workers", "threads"):
        v = getattr(args, opt)
        if v is not None and not 1 <= v <= MAX_THREADS:
            raise BatchUsage(f"--{opt} must be between 1 and {MAX_THREADS}, got {v}")
    if args.workers is not None and args.ray is None:
        raise BatchUsage("--workers is for --ray (local runs: --jobs)")

    items = expand_inputs(args.inputs)
    files = [it[1] for it in items if it[0] == "file"]
    keys = [input_key(f) for f in files]
    out_real = outdir.resolve()
    protected = sorted(os.path.normcase(str(f.resolve())) for f in files
                       if f.resolve().parent == out_real)
    for fname in (TABLE_PARQUET, TABLE_JSONL, JOURNAL):
        if os.path.normcase(str(out_real / fname)) in protected:
            raise BatchUsage(f"refusing to run: {display(out_real / fname)} is an input and would be overwritten")

    threads = args.threads
    jobs = args.jobs or max(1, cores() // (threads or 1))
    if threads is None:
        threads = max(1, cores() // jobs) if args.ray is None else 1
    max_faces = 0 if args.all_faces else (args.max_faces or 1)  # 0 = all faces
    opts = {"score_threshold": args.score_threshold, "presence_threshold": args.presence_threshold,
            "max_faces": max_faces, "full_range": args.full_range, "num_threads": threads, "sex": args.sex,
            **detector_options(args)}
    from .options import PredictorOptions
    PredictorOptions(**opts)  # bad values are a usage error here, not in every worker
    bundle = Bundle.load(args.bundle)  # validated once here; each worker loads it again, once
    from .predictor import landmarker_key
    landmarker_key(bundle, bool(opts.get("refine_landmarks")))  # a bundle lacking the model: said once here
    fingerprint = _fingerprint(args, opts, bundle)

    out = OutputDir(outdir)
    lock = _Lock(out.path)
    journal: Optional[Journal] = None
    try:
        for fname in (TABLE_PARQUET, TABLE_JSONL):
            if not _is_our_table(out.path / fname):
                raise BatchUsage(f"refusing to overwrite {display(out.path / fname)}: it is not a cranio batch table")
        _remove_stale_temporaries(out.path)
        rows = load_rows(out.path)
        names = _assign_names(files, keys, rows)
        # Refuse up front if a fixed output name would land on an input (as cranio predict).
        for k in keys:
            n = names[k]
            for cand in (f"{n}.json", f"{n}.skull.{args.format}", f"{n}.overlay.png", *(f"{n}.skull_{v}.png" for v in views)):
                if os.path.normcase(str(out_real / cand)) in protected:
                    raise BatchUsage(f"refusing to run: output {display(out_real / cand)} would overwrite an input file")

        todo: List[Task] = []
        for i, (f, k) in enumerate(zip(files, keys)):
            if args.redo or not _is_done(rows.get(k), f, fingerprint, out.path):
                todo.append((i, k, names[k], str(f.resolve())))
        n_skipped = len(files) - len(todo)
        bad_rows = []
        for kind, name, why in items:
            if kind == "bad":
                r = new_row(name, "", fingerprint)
                r["status"], r["message"] = "unreadable", f"{name}: {why}"
                bad_rows.append(r)

        # absolute paths: Ray workers do not share the driver's working directory
        bundle_arg = str(Path(args.bundle).resolve()) if args.bundle and os.path.exists(args.bundle) else args.bundle
        job = Job(out=str(out.path.resolve()), bundle=bundle_arg, options=opts,
                  outputs={"format": args.format, "parts": args.parts, "overlay": args.overlay,
                           "overlay_mode": args.overlay_mode, "render": args.render},
                  units=units, protected=protected, fingerprint=fingerprint)
        if todo and args.ray is not None:
            from .batch_ray import connect
            connect(args.ray)  # a cluster that cannot be reached fails here, before the bar and the journal
        journal = Journal(out)
        progress = Progress(len(files) + len(bad_rows), n_skipped, args.quiet)
        for r in bad_rows:
            progress.row(r)
        if n_skipped and not args.quiet:
            progress.problem(f"{n_skipped} of {len(files)} inputs already done in {display(outdir)} (kept; --redo to redo)")

        def on_row(row: Dict[str, Any]) -> None:
            rows[row["path"]] = row
            journal.append(row)
            progress.row(row)

        interrupted = False
        try:
            if todo:
                if args.ray is not None:
                    from .batch_ray import run_ray
                    run_ray(args.ray, job, todo, args.workers, threads, on_row)
                else:
                    run_local(job, todo, jobs, on_row)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            progress.close()
            journal.close()
            # the table holds this run's inputs (done before or now), in input order; the journal keeps all
            table = [rows[k] for k in keys if k in rows] + bad_rows
            out.write_all({TABLE_PARQUET: parquet_bytes(table), TABLE_JSONL: jsonl_bytes(table),
                           JOURNAL: jsonl_bytes(rows.values())})
    finally:
        lock.release()
        out.close()
    if interrupted:
        raise KeyboardInterrupt
    n = {s: sum(1 for r in table if r["status"] == s) for s in STATUSES}
    if not args.quiet:
        missing = len(files) + len(bad_rows) - len(table)
        sys.stderr.write(f"cranio batch: {n['ok']}/{len(files) + len(bad_rows)} inputs with a face, {n['no-face']} "
                         f"without, {n['unreadable']} unreadable, {n['error']} errors"
                         + (f", {missing} not done" if missing else "")
                         + f" ({n_skipped} already done); table: {display(outdir / TABLE_PARQUET)}\n")
    if n["error"]:
        return EXIT_OUTPUT
    if n["unreadable"]:
        return EXIT_UNREADABLE
    if n["no-face"]:
        return EXIT_NO_FACE
    return EXIT_OK
