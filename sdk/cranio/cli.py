"""The ``cranio`` command line: ``predict``, ``batch`` (sdk/cranio/batch.py), ``info``, ``bench``.

Exit codes of ``cranio predict``: 0 every input gave at least one face; 3 some input had no face;
4 some input could not be read (takes precedence over 3); 5 an output could not be written (the
output folder cannot be created or written, a full disk; takes precedence over 4 and 3); 2 usage or
configuration error (bad arguments, invalid bundle, an output that would overwrite an input).
``cranio batch``: the same codes over the results table (5 also for an input whose worker failed).
``info``/``bench``: 0 or 2. A reader that goes away (``cranio info | head``) is not an error.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from . import __version__
from .errors import BundleError, CranioError, NoFaceInScan, OutputError
from .fsio import display, input_problem

EXIT_OK, EXIT_USAGE, EXIT_NO_FACE, EXIT_UNREADABLE, EXIT_OUTPUT = 0, 2, 3, 4, 5
#: --threads above this is a usage error (ONNX Runtime would try to start them all)
MAX_THREADS = 256
IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff", ".jp2", ".pgm", ".ppm", ".pbm", ".pnm"}
SCAN_EXTS = {".obj", ".ply", ".stl"}


class _UsageError(Exception):
    pass


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cranio", description="Skull mesh from a face photo (reference model, "
                                                            "not for clinical use).")
    ap.add_argument("--version", action="version", version=f"cranio {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="{predict,batch,info,bench}")
    sub.required = True

    p = sub.add_parser("predict", help="photos (or face scans) -> skull meshes + JSON",
                       description="Writes OUTDIR/<name>.skull.<ext> and OUTDIR/<name>.json per input "
                                   "(<name>.face<i>.skull.<ext> when several faces). Inputs are never overwritten.")
    p.add_argument("inputs", nargs="+", metavar="IMAGE_OR_DIR", help="image files, .obj/.ply/.stl face scans, "
                   "a video of one person (.mp4 .mov .avi .mkv .webm .m4v: one skull from its best-spread frames), "
                   "or directories of images and scans (not recursive)")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output directory (created if needed)")
    p.add_argument("--format", default="obj", choices=["obj", "ply", "stl", "glb"], help="mesh format (default obj)")
    p.add_argument("--parts", action="store_true", help="also write one mesh per part (cranium, mandible, teeth)")
    p.add_argument("--overlay", action="store_true", help="write OUTDIR/<name>.overlay.png (skull over the photo)")
    p.add_argument("--overlay-mode", default="fill", choices=["fill", "wireframe", "uncertainty"])
    p.add_argument("--render", choices=["front", "side", "both"],
                   help="also write the skull alone, 512x512 PNG: OUTDIR/<name>.skull_front.png (facing it) and/or "
                        "<name>.skull_side.png (the subject's left); photos and scans")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--all-faces", action="store_true", help="every detected face, not only the best one")
    g.add_argument("--max-faces", type=int, metavar="N", help="at most N faces per image (default 1)")
    g.add_argument("--same-person", action="store_true",
                   help="the photos show ONE person: write one skull OUTDIR/person.skull.<ext> and OUTDIR/person.json "
                        "(every input with its pose and whether it was used; docs/result_schema.md)")
    p.add_argument("--joint", action="store_true",
                   help="with --same-person or a video: fit one face shape to all kept views' landmarks in perspective "
                        "instead of averaging the views' shapes; kept only when plausible, else the average (the JSON's "
                        "combination says which). Measured on synthetic photos only (benchmarks/results/multiview.md)")
    st = p.add_mutually_exclusive_group()  # PredictorOptions.output_face_params / output_skull
    st.add_argument("--landmarks-only", action="store_true",
                    help="detector and landmarks only: no face fit, no skull (the JSON has no face_params or "
                         "skull_coeffs and no mesh is written; photos only)")
    st.add_argument("--no-skull", action="store_true",
                    help="detector, landmarks and face fit, no skull (no mesh is written; photos only)")
    _common(p)
    p.add_argument("--full-range", action="store_true", help="full-range detector (small or distant faces)")
    _detector_flags(p)
    p.add_argument("--sex", default="unknown", choices=["unknown", "female", "male"],
                   help="sex covariate of the skull regressor (default unknown)")
    p.add_argument("--score-threshold", type=float, metavar="S", help="detector score threshold (default: bundle's)")
    p.add_argument("--presence-threshold", type=float, metavar="P", help="landmark presence threshold")
    p.add_argument("--scan-units", default="mm", metavar="U",
                   help="unit of .obj/.ply/.stl scan inputs: mm (default), cm, m, in, auto, or mm per unit")
    _session_cache_flag(p, default_on=True)
    p.add_argument("--json", action="store_true", help="also print each result as one JSON line on stdout")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output on stderr")

    _batch_parser(sub)

    i = sub.add_parser("info", help="summarise and validate a bundle")
    i.add_argument("--bundle", metavar="PATH", help="bundle directory, .zip, or the name of an embedded bundle (default: the embedded 'default')")
    i.add_argument("--json", action="store_true", help="print the summary as JSON")

    b = sub.add_parser("bench", help="per-stage latency, cold start and peak memory")
    b.add_argument("--image", metavar="PATH", help="photo to run (default: the packaged 640x480 sample)")
    b.add_argument("--runs", type=int, default=50)
    b.add_argument("--warmup", type=int, default=3)
    b.add_argument("--full-range", action="store_true")
    _common(b)
    _session_cache_flag(b)
    b.add_argument("--json", action="store_true", help="print the measurements as JSON")
    return ap


def _session_cache_flag(p: argparse.ArgumentParser, default_on: bool = False) -> None:
    p.add_argument("--session-cache", metavar="DIR",
                   help="keep ONNX Runtime's optimised graphs in DIR (this machine's cache: later runs start "
                        "faster, the same results; PredictorOptions.session_cache_dir)"
                        + ("; default $CRANIO_SESSION_CACHE, else $XDG_CACHE_HOME/cranio/sessions or "
                           "~/.cache/cranio/sessions" if default_on else ""))
    if default_on:
        p.add_argument("--no-session-cache", action="store_true", help="open the sessions without the cache")


def _session_cache_dir(args: argparse.Namespace) -> Optional[str]:
    """predict's cache: --session-cache, else the per-user default (docs/session_cache.md, "The CLIs' default")."""
    if getattr(args, "no_session_cache", False):
        if args.session_cache is not None:
            raise _UsageError("--session-cache and --no-session-cache contradict each other")
        return None
    if args.session_cache is not None:
        return args.session_cache
    from .session import default_cache_dir

    d = default_cache_dir()
    return None if d is None else str(d)


def _batch_parser(sub: Any) -> None:
    p = sub.add_parser("batch", help="many photos: parallel, resumable, with a results table (cranio[batch], cranio[ray])",
                       description="Like predict, on worker processes (--jobs) or a Ray cluster (--ray), writing "
                                   "OUTDIR/results.parquet and results.jsonl (one row per input). A rerun skips the "
                                   "inputs whose outputs are complete and redoes the rest.")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="image files, .obj/.ply/.stl scans, directories of them "
                   "(not recursive), glob patterns ('photos/**/*.jpg'), or .txt/.csv/.parquet lists of paths")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output directory (created if needed)")
    w = p.add_mutually_exclusive_group()
    w.add_argument("--jobs", type=int, metavar="N", help="local worker processes (default: one per core)")
    w.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                   help="run on Ray Data: the cluster at ADDRESS (e.g. auto, ray://head:10001), or a local Ray")
    p.add_argument("--workers", type=int, metavar="N", help="with --ray: actors (default: cluster CPUs / threads)")
    p.add_argument("--threads", type=int, metavar="N",
                   help="ONNX Runtime threads per worker (default: cores / workers, at least 1)")
    p.add_argument("--redo", action="store_true", help="predict every input again, even those already done")
    p.add_argument("--format", default="obj", choices=["obj", "ply", "stl", "glb"], help="mesh format (default obj)")
    p.add_argument("--parts", action="store_true", help="also write one mesh per part (cranium, mandible, teeth)")
    p.add_argument("--overlay", action="store_true", help="write OUTDIR/<name>.overlay.png (skull over the photo)")
    p.add_argument("--overlay-mode", default="fill", choices=["fill", "wireframe", "uncertainty"])
    p.add_argument("--render", choices=["front", "side", "both"], help="also write the skull alone (as predict)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--all-faces", action="store_true", help="every detected face, not only the best one")
    g.add_argument("--max-faces", type=int, metavar="N", help="at most N faces per image (default 1)")
    p.add_argument("--bundle", metavar="PATH", help="bundle directory, .zip, or the name of an embedded bundle")
    p.add_argument("--full-range", action="store_true", help="full-range detector (small or distant faces)")
    _detector_flags(p)
    p.add_argument("--sex", default="unknown", choices=["unknown", "female", "male"],
                   help="sex covariate of the skull regressor (default unknown)")
    p.add_argument("--score-threshold", type=float, metavar="S", help="detector score threshold (default: bundle's)")
    p.add_argument("--presence-threshold", type=float, metavar="P", help="landmark presence threshold")
    p.add_argument("--scan-units", default="mm", metavar="U", help="unit of scan inputs (as predict)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary (problems are still said)")


def _detector_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-fallback", action="store_true",
                   help="short-range detector only: no full-range pass when it finds fewer faces than asked")
    p.add_argument("--no-recrop", action="store_true",
                   help="no second crop from the landmarks when presence is low or the roll is off")
    p.add_argument("--refine-landmarks", action="store_true",
                   help="the bundle's 478-point attention mesh (refined eyes and lips, iris) instead of the "
                        "468-point landmarker, as MediaPipe's refine_landmarks (finds fewer hard faces)")


def detector_options(args: argparse.Namespace) -> Dict[str, bool]:
    """PredictorOptions' fallback / recrop / refine_landmarks from --no-fallback / --no-recrop /
    --refine-landmarks (checked by _predict_settings).
    Only the flags given: batch's resume fingerprint of a default run stays what it was before them."""
    opts: Dict[str, bool] = {k: False for k, off in (("fallback", args.no_fallback), ("recrop", args.no_recrop)) if off}
    if getattr(args, "refine_landmarks", False):
        opts["refine_landmarks"] = True
    return opts


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", metavar="PATH", help="bundle directory, .zip, or the name of an embedded bundle (default: the embedded 'default')")
    p.add_argument("--threads", type=int, default=1, metavar="N", help="ONNX Runtime threads per model (default 1)")


def _safe_streams() -> None:
    # File names that are not UTF-8 reach us as surrogates; printing one must not abort the batch.
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.reconfigure(errors="backslashreplace")
        except (AttributeError, ValueError, OSError):
            pass


def _quiet_opencv() -> None:
    # OpenCV's own log lines ("[ERROR:0@..] global grfmt_tiff.cpp ...") for a corrupt file would stand
    # beside our one message naming the file and the problem.
    try:
        import cv2
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except (ImportError, AttributeError):
        pass


def _stdout_gone() -> None:
    """The reader of stdout went away (``| head``): send the rest to /dev/null, quietly."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass


def _emit(text: str) -> None:
    """One line on stdout; a closed pipe stops the printing, not the run."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        _stdout_gone()


def _idle_blas_threads_sleep() -> None:
    # numpy's OpenBLAS starts one worker per core at import, and each spins ~2^28 cycles waiting for work
    # before it sleeps: on 2 cores ~120-200 ms of CPU for nothing at every start (the CLI's own numpy work
    # is elementwise; ONNX Runtime has its own threads). A short timeout makes them sleep at once; the
    # thread count, so every BLAS result, stays the same. Only before numpy loads, and the user's own
    # setting wins.
    if "numpy" not in sys.modules:
        os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")


def main(argv: Optional[Sequence[str]] = None) -> int:
    _idle_blas_threads_sleep()
    _safe_streams()
    _quiet_opencv()
    ap = _parser()
    args = ap.parse_args(argv)  # argparse exits with 2 on usage errors
    try:
        if args.command == "predict":
            rc = _predict(args)
        elif args.command == "batch":
            from .batch import run_batch
            rc = run_batch(args)
        elif args.command == "info":
            rc = _info(args)
        else:
            rc = _bench(args)
        sys.stdout.flush()  # here, so a closed pipe is met inside the handler below, not at exit
        return rc
    except BrokenPipeError:
        _stdout_gone()
        return EXIT_OK
    except OutputError as e:
        print(f"cranio {args.command}: error: {e}", file=sys.stderr)
        return EXIT_OUTPUT
    except (_UsageError, BundleError, CranioError, ValueError) as e:
        print(f"cranio {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("cranio: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print(f"cranio {args.command}: error: out of memory", file=sys.stderr)
        return 1
    except Exception as e:  # a bug: say so in one line, never a traceback
        print(f"cranio {args.command}: internal error ({type(e).__name__}: {e}); please report it", file=sys.stderr)
        return 1


# -- predict -------------------------------------------------------------------------------------

def _expand(inputs: Sequence[str]) -> List[Tuple[str, Any, str]]:
    """The inputs in the order given (a directory's files sorted): ("file", path, "") to process, or
    ("bad", name, problem) to report in its place. Explicit files are kept whatever their extension."""
    items: List[Tuple[str, Any, str]] = []
    seen = set()

    def add(q: Path) -> None:
        key = os.path.normcase(str(q.resolve()))
        if key not in seen:  # the same file named twice is processed once
            seen.add(key)
            items.append(("file", q, ""))

    for a in inputs:
        p = Path(a)
        if p.is_dir():
            found = 0
            try:
                entries = sorted(p.iterdir())
            except OSError as e:
                items.append(("bad", display(a), f"cannot list directory ({e.strerror or e})"))
                continue
            for q in entries:
                if q.suffix.lower() not in IMAGE_EXTS | SCAN_EXTS:
                    continue
                why = input_problem(q)
                if why is not None and why.startswith("is a directory"):
                    continue  # not recursive
                if why is not None:  # a dangling link, a link loop, a FIFO: said, not skipped silently
                    items.append(("bad", display(q), why))
                    found += 1
                elif not _is_cranio_output(q):
                    add(q)
                    found += 1
            if not found:
                items.append(("bad", display(a), "directory contains no images or scans"))
            continue
        why = input_problem(p)
        if why is not None:
            items.append(("bad", display(a), why))
        else:
            add(p)
    return items


def _is_cranio_output(p: Path) -> bool:
    """Our own outputs (<name>.skull[.part].<ext>, <name>.overlay.png, <name>.skull_front.png,
    <name>.skull_side.png) are not picked up from directories,
    so re-running with -o pointing into an input directory does not feed skulls back in as scans. A mesh
    is ours only if its header says so: a user's scan that happens to be named x.skull.obj is an input
    (and is then never overwritten)."""
    n = p.name.lower()
    if n.endswith(_OWN_PNGS):
        return True
    if ".skull." not in n:
        return False
    try:
        with open(p, "rb") as f:  # a regular file (checked by the caller)
            head = f.read(512)
    except OSError:
        return False
    return b"cranio skull mesh" in head or b'"generator":"cranio"' in head


_OWN_PNGS = (".overlay.png", ".skull_front.png", ".skull_side.png")
_FACE_SUFFIX = re.compile(r"(.+)\.face\d+", re.IGNORECASE)


def _output_names(files: Sequence[Path]) -> List[str]:
    """Output base names, all reserved before anything is written: the stem; the full file name when stems
    collide or a stem is another input's per-face name (x.face0 beside x, whose faces are written as
    x.face<i>.skull.<ext>); then -2, -3, ... Names are valid UTF-8 (undecodable bytes become U+FFFD)."""
    stems = [display(f.stem) for f in files]
    lower = [s.lower() for s in stems]
    stemset = set(lower)
    count = Counter(lower)  # not list.count: cranio batch names 100k inputs at once

    def per_face_of_other(s: str) -> bool:
        m = _FACE_SUFFIX.fullmatch(s)
        return m is not None and m.group(1).lower() in stemset

    names = [display(f.name) if count[s.lower()] > 1 or per_face_of_other(s) else s
             for f, s in zip(files, stems)]
    used: Dict[str, int] = {}
    face_prefixes = set()  # x for every used x.face<i>

    def taken(n: str) -> bool:
        k = n.lower()
        m = _FACE_SUFFIX.fullmatch(k)
        return k in used or k in face_prefixes or (m is not None and m.group(1) in used)

    out = []
    for n in names:
        base, i = n, 1
        while taken(n):  # case-insensitive file systems
            i += 1
            n = f"{base}-{i}"
        used[n.lower()] = 1
        m = _FACE_SUFFIX.fullmatch(n.lower())
        if m:
            face_prefixes.add(m.group(1))
        out.append(n)
    return out


class _Progress:
    def __init__(self, total: int, quiet: bool):
        self.total, self.quiet = total, quiet
        self.tty = sys.stderr.isatty()
        self.t0 = time.perf_counter()

    def item(self, i: int, name: str, msg: str) -> None:
        if self.quiet:
            return
        if self.tty:
            width = 24
            done = int(width * i / max(1, self.total))
            bar = "#" * done + "." * (width - done)
            sys.stderr.write(f"\r\x1b[K[{bar}] {i}/{self.total} {name}: {msg}")
            if i == self.total:
                sys.stderr.write("\n")
        else:
            sys.stderr.write(f"[{i}/{self.total}] {name}: {msg}\n")
        sys.stderr.flush()

    def problem(self, name: str, msg: str) -> None:
        # problems always go out, even with --quiet: they are why the exit code is not 0
        if self.tty and not self.quiet:
            sys.stderr.write("\r\x1b[K")
        sys.stderr.write(f"cranio predict: {msg if msg.startswith(name) else name + ': ' + msg}\n")
        sys.stderr.flush()


def _scan_units(value: str) -> Any:
    """--scan-units: a unit name, 'auto', or a positive finite number of mm per scan unit."""
    from .scan_fit import UNITS_MM
    try:
        f = float(value)
    except ValueError:
        if value in UNITS_MM or value == "auto":
            return value
        raise _UsageError(f"--scan-units must be one of {', '.join(sorted(UNITS_MM))}, auto, or a positive "
                          f"number of mm per scan unit; got {value!r}") from None
    if not math.isfinite(f) or f <= 0:
        raise _UsageError(f"--scan-units must be a positive finite number of mm per scan unit, got {value!r}")
    return f


def _render_views(value: Optional[str]) -> Tuple[str, ...]:
    """--render: the standard views to write (none without the option)."""
    return () if value is None else ("front", "side") if value == "both" else (value,)


def _png(img, what: str) -> bytes:
    import cv2
    ok, buf = cv2.imencode(".png", img[:, :, ::-1])
    if not ok:
        raise OutputError(f"{what}: PNG encoding failed")
    return buf.tobytes()


def _predict_settings(args: argparse.Namespace, usage: type) -> Tuple[Any, Any, Path]:
    """The checks ``predict`` and ``batch`` share: (scan units, render views, output folder); bad values
    raise ``usage`` (each command's usage error)."""
    if args.max_faces is not None and args.max_faces < 1:
        raise usage(f"--max-faces must be >= 1, got {args.max_faces}")
    if args.full_range and args.no_fallback:  # the fallback is the full-range pass behind the short-range one
        raise usage("--no-fallback is for the short-range detector; --full-range runs the full-range one alone")
    units = _scan_units(args.scan_units)
    views = _render_views(args.render)
    outdir = Path(args.output)
    if outdir.exists() and not outdir.is_dir():
        raise usage(f"-o {display(outdir)}: exists and is not a directory")
    return units, views, outdir


def _predict(args: argparse.Namespace) -> int:
    from .fsio import OutputDir
    from .options import PredictorOptions
    from .person import NoUsableView
    from .predictor import Predictor

    if not 1 <= args.threads <= MAX_THREADS:
        raise _UsageError(f"--threads must be between 1 and {MAX_THREADS}, got {args.threads}")
    units, views, outdir = _predict_settings(args, _UsageError)
    items = _expand(args.inputs)
    files = [it[1] for it in items if it[0] == "file"]
    names = dict(zip(files, _output_names(files)))
    ext = args.format
    input_keys = {os.path.normcase(str(f.resolve())) for f in files}
    out_real = outdir.resolve()

    def is_input(p: Path) -> bool:
        return os.path.normcase(str(p.resolve())) in input_keys

    # Refuse up front if a fixed output name would land on an input (e.g. -o . with photo.json as input).
    for f in files:
        n = names[f]
        for cand in (f"{n}.json", f"{n}.skull.{ext}", f"{n}.overlay.png", *(f"{n}.skull_{v}.png" for v in views)):
            if is_input(out_real / cand):
                raise _UsageError(f"refusing to run: output {display(out_real / cand)} would overwrite an input file")

    from .video import VIDEO_EXTS
    videos = [f for f in files if f.suffix.lower() in VIDEO_EXTS]
    bad = [o for o, on in (("--overlay", args.overlay), ("--render", args.render)) if on]
    if videos and bad:  # a video gives one skull of a person, not a photo to draw on
        raise _UsageError(f"{display(videos[0])} is a video: {', '.join(bad)} not supported with video input")
    if args.joint and not (args.same_person or videos):
        raise _UsageError("argument --joint: only with --same-person or a video input")
    stage_flag = "--landmarks-only" if args.landmarks_only else "--no-skull" if args.no_skull else None
    if stage_flag:  # stages skipped: no skull to write, draw or combine
        no_photo = [f for f in files if f.suffix.lower() in SCAN_EXTS or f.suffix.lower() in VIDEO_EXTS]
        clash = [o for o, on in (("--parts", args.parts), ("--overlay", args.overlay), ("--render", args.render),
                                 ("--same-person", args.same_person)) if on]
        if clash:
            raise _UsageError(f"{stage_flag} writes no skull: not allowed with {', '.join(clash)}")
        if no_photo:
            raise _UsageError(f"{stage_flag} is for photos: {display(no_photo[0])} is a scan or a video")
    max_faces = 0 if args.all_faces else (args.max_faces or 1)  # PredictorOptions: 0 = all faces
    opts = PredictorOptions(score_threshold=args.score_threshold, presence_threshold=args.presence_threshold,
                            max_faces=max_faces, full_range=args.full_range, num_threads=args.threads, sex=args.sex,
                            output_face_params=not args.landmarks_only,
                            output_skull=not (args.landmarks_only or args.no_skull), **detector_options(args),
                            session_cache_dir=_session_cache_dir(args))
    predictor = Predictor.from_bundle(args.bundle, options=opts)
    if getattr(args, "same_person", False):
        return _predict_person(predictor, items, outdir, args, is_input)
    out = OutputDir(outdir)  # created and probed for writing before any input is read

    progress = _Progress(len(items), args.quiet)
    n_unreadable, n_noface, n_output = 0, 0, 0
    claimed: Dict[str, Path] = {}  # output name (lower case) -> the input it belongs to, for the batch
    def report(count: int, label: str, name: str, msg: str, status: str) -> None:
        """One input that gave no skull: the problem line, its progress line, its JSON error record."""
        progress.problem(label, msg)
        progress.item(count, name, status)
        if args.json:
            from .result_json import dumps, error_dict
            _emit(dumps(error_dict(label, msg)))

    try:
        for count, (kind, f, why) in enumerate(items, 1):
            if kind == "bad":
                n_unreadable += 1
                report(count, f, f, why, "skipped")
                continue
            t = time.perf_counter()
            label = display(f)
            try:
                nf = _predict_one(predictor, f, names[f], out, args, is_input, claimed, units)
            except OutputError as e:  # our side: the input was fine
                n_output += 1
                report(count, label, display(f.name), str(e), "output not written")
                continue
            except (NoFaceInScan, NoUsableView) as e:  # a scan / video read fine with no face in it: exit 3
                n_noface += 1
                report(count, label, display(f.name), str(e), "no face")
                continue
            except (CranioError, OSError) as e:  # bad file, or a model failing on it: report and keep going
                n_unreadable += 1
                msg = str(e) if isinstance(e, CranioError) else f"{label}: {e.strerror or e}"
                report(count, label, display(f.name), msg, "could not be read")
                continue
            if nf == 0:
                n_noface += 1
            progress.item(count, display(f.name),
                          f"{nf} face{'s' if nf != 1 else ''} ({(time.perf_counter() - t) * 1000:.0f} ms)")
    finally:
        out.close()
    if not args.quiet:
        total = len(items)
        sys.stderr.write(f"cranio predict: {total - n_unreadable - n_noface - n_output}/{total} inputs with a face, "
                         f"{n_noface} without, {n_unreadable} unreadable"
                         + (f", {n_output} with outputs not written" if n_output else "")
                         + f"; outputs in {display(outdir)}\n")
    if n_output:
        return EXIT_OUTPUT
    if n_unreadable:
        return EXIT_UNREADABLE
    if n_noface:
        return EXIT_NO_FACE
    return EXIT_OK


def _predict_one(predictor: Any, f: Path, name: str, out: Any, args: argparse.Namespace, is_input,
                 claimed: Dict[str, Path], units: Any, docs: Optional[List[Dict[str, Any]]] = None) -> int:
    """Predicts one input and writes its files; returns the number of faces. ``docs`` (``cranio batch``)
    receives the result document that was written."""
    from .image import load_image
    from .result_json import dumps, result_dict

    from .video import VIDEO_EXTS

    ext = args.format
    is_scan = f.suffix.lower() in SCAN_EXTS
    video = None
    if f.suffix.lower() in VIDEO_EXTS:
        if docs is not None:  # batch rows hold photo and scan results
            raise CranioError(f"{display(f)}: a video is for cranio predict (one skull per video), not cranio batch")
        video = predictor.predict_video(f, joint=getattr(args, "joint", False))
        faces, image_size, rgb = [], None, None
    elif is_scan:
        faces = predictor.predict_scan(f, units=units)
        for face in faces:  # a face far outside the model's prior: the skull is a guess, say so
            if face.scan_fit and not face.scan_fit.get("plausible", True):
                sys.stderr.write(f"cranio predict: warning: {display(f)}: the fitted face is implausible (shape "
                                 f"Mahalanobis distance {face.scan_fit['mahalanobis']:.1f} > "
                                 f"{face.scan_fit['mahalanobis_limit']:.1f}); the skull may be wrong\n")
        image_size, rgb = None, None
    else:
        rgb = load_image(f)
        image_size = (rgb.shape[1], rgb.shape[0])
        faces = predictor.predict_rgb(rgb)

    files: Dict[str, bytes] = {}  # written all or nothing, the JSON last

    def target(fname: str) -> str:
        p = out.path / fname
        if is_input(p):
            raise OutputError(f"refusing to overwrite input file {display(p)}")
        owner = claimed.get(fname.lower())
        if owner is not None and owner != f:
            raise OutputError(f"output {display(p)} is already written for {display(owner)}")
        return fname

    if video is not None:
        return _write_video(predictor, f, name, video, out, args, target, claimed)
    outputs: List[Dict[str, Any]] = []
    for i, face in enumerate(faces):
        base = name if len(faces) == 1 else f"{name}.face{i}"
        rec: Dict[str, Any] = {}
        if face.skull is None:  # --landmarks-only / --no-skull: nothing but the JSON entry
            outputs.append(rec)
            continue
        p = target(f"{base}.skull.{ext}")
        files[p] = face.skull.to_bytes(ext)
        rec["skull"] = p
        if args.parts:
            parts = {}
            for part, mesh in face.skull.split_parts().items():
                pp = target(f"{base}.skull.{part}.{ext}")
                files[pp] = mesh.to_bytes(ext)
                parts[part] = pp
            rec["parts"] = parts
        views = _render_views(args.render)
        if views:  # the skull alone from standard views, in the head frame (scans too)
            from .overlay import render_view, skull_in_head_frame
            head = skull_in_head_frame(face)
            rec["render"] = {}
            for view in views:
                pv = target(f"{base}.skull_{view}.png")
                files[pv] = _png(render_view(head, view), f"{display(f)}: the {view} view")
                rec["render"][view] = pv
        outputs.append(rec)
    extra: Dict[str, Any] = {}
    if args.overlay and rgb is not None:
        from .overlay import render_overlay
        po = target(f"{name}.overlay.png")
        files[po] = _png(render_overlay(rgb, faces, mode=args.overlay_mode), f"{display(f)}: the overlay")
        extra["outputs"] = {"overlay": po}
    doc = result_dict(display(f), image_size, predictor.bundle, faces, outputs,
                      input_type="scan" if is_scan else "image", extra=extra)
    files[target(f"{name}.json")] = (dumps(doc, indent=1) + "\n").encode("utf-8")
    for fname in files:
        claimed[fname.lower()] = f
    out.write_all(files)
    if docs is not None:
        docs.append(doc)
    if args.json:
        _emit(dumps(doc))
    return len(faces)


def _write_video(predictor: Any, f: Path, name: str, video: Any, out: Any, args: argparse.Namespace, target,
                 claimed: Dict[str, Path]) -> int:
    """A video input: one skull <name>.skull.<ext> and <name>.json (schema cranio.person, input_type video,
    each view with its frame index and time; docs/result_schema.md)."""
    from .result_json import dumps

    files: Dict[str, bytes] = {}
    rec: Dict[str, Any] = {"skull": target(f"{name}.skull.{args.format}")}
    files[rec["skull"]] = video.person.skull.to_bytes(args.format)
    if args.parts:
        rec["parts"] = {}
        for part, mesh in video.person.skull.split_parts().items():
            rec["parts"][part] = target(f"{name}.skull.{part}.{args.format}")
            files[rec["parts"][part]] = mesh.to_bytes(args.format)
    doc: Dict[str, Any] = {"schema": "cranio.person", "schema_version": 1, "input": display(f),
                           "bundle": {"name": predictor.bundle.name, "version": predictor.bundle.version}}
    doc.update(video.to_dict())
    doc["outputs"] = rec
    files[target(f"{name}.json")] = (dumps(doc, indent=1) + "\n").encode("utf-8")
    for fname in files:
        claimed[fname.lower()] = f
    out.write_all(files)
    if not args.quiet:
        _note_joint_fallback(video.person, f"{display(f)}: ")
    if args.json:
        _emit(dumps(doc))
    return 1


def _note_joint_fallback(res: Any, where: str = "") -> None:
    """--joint ran the joint fit but its shape was implausible: say that the average is used (the JSON has it)."""
    if res.joint_mahalanobis2 is not None and res.combination == "mean":
        sys.stderr.write(f"cranio predict: {where}--joint: the joint fit was not kept (Mahalanobis² "
                         f"{res.joint_mahalanobis2:.1f} > {res.joint_max_mahalanobis2:.1f}); the views' average is used\n")


def _predict_person(predictor: Any, items: List[Tuple[str, Any, Any]], outdir: Path, args: argparse.Namespace,
                    is_input) -> int:
    """``predict --same-person``: one skull from all the photos (sdk/cranio/person.py). Any unreadable
    input or scan is an error (nothing written); images without a face are listed as unused."""
    from .fsio import OutputDir
    from .image import load_image
    from .person import NoUsableView
    from .result_json import dumps
    from .video import VIDEO_EXTS

    unsupported = [o for o, on in (("--parts", args.parts), ("--overlay", args.overlay), ("--render", args.render)) if on]
    if unsupported:
        raise _UsageError(f"--same-person writes one skull and its JSON; {', '.join(unsupported)} not supported with it")
    rgbs, labels = [], []
    for kind, f, why in items:
        if kind == "bad":
            sys.stderr.write(f"cranio predict: {f}: {why}\n")
            return EXIT_UNREADABLE
        if f.suffix.lower() in SCAN_EXTS:
            raise _UsageError(f"--same-person takes photos only, {display(f)} is a scan")
        if f.suffix.lower() in VIDEO_EXTS:
            raise _UsageError(f"--same-person takes photos; a video ({display(f)}) is one person already: "
                              f"cranio predict {display(f)} -o OUTDIR")
        try:
            rgbs.append(load_image(f))
        except (CranioError, OSError) as e:
            sys.stderr.write(f"cranio predict: {e if isinstance(e, CranioError) else f'{display(f)}: {e.strerror or e}'}\n")
            return EXIT_UNREADABLE
        labels.append(display(f))
    try:
        res = predictor.predict_person(rgbs, joint=args.joint)
    except NoUsableView as e:
        sys.stderr.write(f"cranio predict: {e}\n")
        return EXIT_NO_FACE
    skull = f"person.skull.{args.format}"
    doc: Dict[str, Any] = {"schema": "cranio.person", "schema_version": 1,
                           "bundle": {"name": predictor.bundle.name, "version": predictor.bundle.version}}
    doc.update(res.to_dict())
    for v, label, rgb in zip(doc["views"], labels, rgbs):
        v["input"] = label
        v["image_size"] = [int(rgb.shape[1]), int(rgb.shape[0])]
    doc["outputs"] = {"skull": skull}
    for name in (skull, "person.json"):
        if is_input(outdir.resolve() / name):
            raise _UsageError(f"refusing to run: output {display(outdir / name)} would overwrite an input file")
    with OutputDir(outdir) as out:
        out.write_all({skull: res.skull.to_bytes(args.format), "person.json": (dumps(doc, indent=1) + "\n").encode()})
    if not args.quiet:
        for v in doc["views"]:
            if not v["used"]:
                sys.stderr.write(f"cranio predict: {v['input']}: not used: {v['reason']}\n")
        _note_joint_fallback(res)
        sys.stderr.write(f"cranio predict: one skull from {res.num_used}/{len(labels)} photos; outputs in "
                         f"{display(outdir)}\n")
    if args.json:
        _emit(dumps(doc))
    return EXIT_OK


# -- info ----------------------------------------------------------------------------------------

def _info(args: argparse.Namespace) -> int:
    from .bundle import Bundle
    from .session import open_session

    b = Bundle.load(args.bundle)  # validates schema, paths, sizes, SHA-256, arrays
    models = {}
    for key, spec in b.models.items():
        sess = open_session(b, key)  # validates I/O names, dtypes and fixed dims against ONNX Runtime
        meta = sess.get_modelmeta().custom_metadata_map
        models[key] = {"file": spec.file, "bytes": b.files[spec.file].bytes, "sha256": b.files[spec.file].sha256,
                       "inputs": [t.to_dict() for t in spec.inputs], "outputs": [t.to_dict() for t in spec.outputs],
                       "license": meta.get("license", ""), "version": meta.get("version", ""),
                       "description": meta.get("description", "")}
    arrays = {k: {"file": b.manifest["arrays"][k]["file"], "dtype": str(a.dtype), "shape": list(a.shape)}
              for k, a in b.arrays.items()}
    summary = {"name": b.name, "version": b.version, "source": b.source,
               "description": b.manifest.get("description", ""), "schema_version": b.manifest["schema_version"],
               "total_bytes": sum(f.bytes for f in b.files.values()), "files": len(b.files),
               "checksums": "ok", "io_checked": "ok", "thresholds": b.thresholds, "part_names": b.part_names,
               "models": models, "arrays": arrays, "licenses": b.licenses}
    if args.json:
        print(json.dumps(summary, indent=1))
        return EXIT_OK
    out = [f"bundle {b.name} {b.version}  ({b.source})", f"  {summary['description']}",
           f"  {len(b.files)} files, {summary['total_bytes'] / 1e6:.2f} MB; SHA-256 and byte counts: ok; "
           f"model I/O vs ONNX Runtime: ok", f"  thresholds: {b.thresholds}", f"  parts: {', '.join(b.part_names)}",
           "models:"]
    kw = max(map(len, models), default=0)  # columns as wide as the longest key / file name
    fw = max((len(m["file"]) for m in models.values()), default=0)
    for key, m in models.items():
        out.append(f"  {key:<{kw}} {m['file']:<{fw}} {m['bytes'] / 1e6:8.3f} MB  sha256 {m['sha256'][:12]}…  "
                   f"licence: {m['license'] or '-'}")
        fmt = lambda ts: ", ".join(f"{t['name']} {t['dtype']}{t['shape']}" for t in ts)
        out.append(f"      in:  {fmt(m['inputs'])}")
        out.append(f"      out: {fmt(m['outputs'])}")
    out.append("arrays:")
    aw = max(map(len, arrays), default=0)
    for key, a in arrays.items():
        out.append(f"  {key:<{aw}} {a['dtype']:<8} {a['shape']}")
    out.append("licences:")
    for lic in b.licenses:
        out.append(f"  {lic.get('component', '?')}: {lic.get('license', '?')} — {lic.get('credit', '')}"
                   + (f" <{lic['url']}>" if lic.get("url") else ""))
    print("\n".join(out))
    return EXIT_OK


# -- bench ---------------------------------------------------------------------------------------

def _bench(args: argparse.Namespace) -> int:
    from .bench import format_bench, run_bench

    if args.runs < 1 or args.warmup < 0 or args.threads < 1:
        raise _UsageError("--runs and --threads must be >= 1, --warmup >= 0")
    try:
        r = run_bench(args.bundle, args.image, runs=args.runs, warmup=args.warmup, threads=args.threads,
                      full_range=args.full_range, session_cache_dir=args.session_cache)
    except FileNotFoundError as e:
        raise _UsageError(str(e)) from None
    print(json.dumps(r, indent=1) if args.json else format_bench(r))
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
