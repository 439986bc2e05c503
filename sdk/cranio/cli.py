"""The ``cranio`` command line: ``predict``, ``info``, ``bench``.

Exit codes of ``cranio predict``: 0 every input gave at least one face; 3 some input had no face;
4 some input could not be read (takes precedence over 3); 2 usage or configuration error (bad
arguments, invalid bundle, an output that would overwrite an input). ``info``/``bench``: 0 or 2.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from . import __version__
from .errors import BundleError, CranioError

EXIT_OK, EXIT_USAGE, EXIT_NO_FACE, EXIT_UNREADABLE = 0, 2, 3, 4
IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff", ".jp2", ".pgm", ".ppm", ".pbm", ".pnm"}
SCAN_EXTS = {".obj", ".ply", ".stl"}


class _UsageError(Exception):
    pass


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cranio", description="Skull mesh from a face photo (reference model, "
                                                            "not for clinical use).")
    ap.add_argument("--version", action="version", version=f"cranio {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="{predict,info,bench}")
    sub.required = True

    p = sub.add_parser("predict", help="photos (or face scans) -> skull meshes + JSON",
                       description="Writes OUTDIR/<name>.skull.<ext> and OUTDIR/<name>.json per input "
                                   "(<name>.face<i>.skull.<ext> when several faces). Inputs are never overwritten.")
    p.add_argument("inputs", nargs="+", metavar="IMAGE_OR_DIR", help="image files, .obj/.ply/.stl face scans, "
                                                                     "or directories of them (not recursive)")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output directory (created if needed)")
    p.add_argument("--format", default="obj", choices=["obj", "ply", "stl", "glb"], help="mesh format (default obj)")
    p.add_argument("--parts", action="store_true", help="also write one mesh per part (cranium, mandible, teeth)")
    p.add_argument("--overlay", action="store_true", help="write OUTDIR/<name>.overlay.png (skull over the photo)")
    p.add_argument("--overlay-mode", default="fill", choices=["fill", "wireframe"])
    g = p.add_mutually_exclusive_group()
    g.add_argument("--all-faces", action="store_true", help="every detected face, not only the best one")
    g.add_argument("--max-faces", type=int, metavar="N", help="at most N faces per image (default 1)")
    _common(p)
    p.add_argument("--full-range", action="store_true", help="full-range detector (small or distant faces)")
    p.add_argument("--sex", choices=["male", "female"], help="sex covariate of the skull regressor (default unknown)")
    p.add_argument("--score-threshold", type=float, metavar="S", help="detector score threshold (default: bundle's)")
    p.add_argument("--presence-threshold", type=float, metavar="P", help="landmark presence threshold")
    p.add_argument("--scan-units", default="mm", metavar="U",
                   help="unit of .obj/.ply/.stl scan inputs: mm (default), cm, m, in, auto, or mm per unit")
    p.add_argument("--json", action="store_true", help="also print each result as one JSON line on stdout")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output on stderr")

    i = sub.add_parser("info", help="summarise and validate a bundle")
    i.add_argument("--bundle", metavar="PATH", help="bundle directory, .zip, or the name of an embedded bundle (default: the embedded 'default')")
    i.add_argument("--json", action="store_true", help="print the summary as JSON")

    b = sub.add_parser("bench", help="per-stage latency, cold start and peak memory")
    b.add_argument("--image", metavar="PATH", help="photo to run (default: the packaged 640x480 sample)")
    b.add_argument("--runs", type=int, default=50)
    b.add_argument("--warmup", type=int, default=3)
    b.add_argument("--full-range", action="store_true")
    _common(b)
    b.add_argument("--json", action="store_true", help="print the measurements as JSON")
    return ap


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", metavar="PATH", help="bundle directory, .zip, or the name of an embedded bundle (default: the embedded 'default')")
    p.add_argument("--threads", type=int, default=1, metavar="N", help="ONNX Runtime threads per model (default 1)")


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)  # argparse exits with 2 on usage errors
    try:
        if args.command == "predict":
            return _predict(args)
        if args.command == "info":
            return _info(args)
        return _bench(args)
    except (_UsageError, BundleError, CranioError, ValueError) as e:
        print(f"cranio {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("cranio: interrupted", file=sys.stderr)
        return 130


# -- predict -------------------------------------------------------------------------------------

def _expand(inputs: Sequence[str]) -> Tuple[List[Path], List[Tuple[str, str]]]:
    """Files to process (explicit files kept whatever their extension), and (input, problem) for bad args."""
    files: List[Path] = []
    bad: List[Tuple[str, str]] = []
    seen = set()
    for a in inputs:
        p = Path(a)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_EXTS | SCAN_EXTS
                           and not _is_cranio_output(q))
            if not found:
                bad.append((a, "directory contains no images or scans"))
            cand = found
        elif p.exists():
            cand = [p]
        else:
            bad.append((a, "file not found"))
            cand = []
        for q in cand:
            key = os.path.normcase(str(q.resolve()))
            if key not in seen:  # the same file named twice is processed once
                seen.add(key)
                files.append(q)
    return files, bad


def _is_cranio_output(p: Path) -> bool:
    """Our own outputs (<name>.skull[.part].<ext>, <name>.overlay.png) are not picked up from directories,
    so re-running with -o pointing into an input directory does not feed skulls back in as scans."""
    n = p.name.lower()
    return ".skull." in n or n.endswith(".overlay.png")


def _output_names(files: Sequence[Path]) -> List[str]:
    """Output base names: the stem; the full file name when stems collide; then -2, -3, ..."""
    stems = [f.stem for f in files]
    lower = [s.lower() for s in stems]
    names = [f.name if lower.count(s.lower()) > 1 else s for f, s in zip(files, stems)]
    used: Dict[str, int] = {}
    out = []
    for n in names:
        key = n.lower()  # case-insensitive file systems
        if key in used:
            used[key] += 1
            n2 = f"{n}-{used[key]}"
            while n2.lower() in used:
                used[key] += 1
                n2 = f"{n}-{used[key]}"
            n = n2
        used.setdefault(n.lower(), 1)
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


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".partial")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _predict(args: argparse.Namespace) -> int:
    from .options import PredictorOptions
    from .predictor import Predictor

    if args.max_faces is not None and args.max_faces < 1:
        raise _UsageError(f"--max-faces must be >= 1, got {args.max_faces}")
    if args.threads < 1:
        raise _UsageError(f"--threads must be >= 1, got {args.threads}")
    outdir = Path(args.output)
    if outdir.exists() and not outdir.is_dir():
        raise _UsageError(f"-o {outdir}: exists and is not a directory")
    files, bad = _expand(args.inputs)
    names = _output_names(files)
    ext = args.format
    input_keys = {os.path.normcase(str(f.resolve())) for f in files}
    out_real = outdir.resolve()

    def is_input(p: Path) -> bool:
        return os.path.normcase(str(p.resolve())) in input_keys

    # Refuse up front if a fixed output name would land on an input (e.g. -o . with photo.json as input).
    for f, n in zip(files, names):
        for cand in (f"{n}.json", f"{n}.skull.{ext}", f"{n}.overlay.png"):
            if is_input(out_real / cand):
                raise _UsageError(f"refusing to run: output {out_real / cand} would overwrite an input file")

    max_faces = None if args.all_faces else (args.max_faces or 1)
    opts = PredictorOptions(score_threshold=args.score_threshold, presence_threshold=args.presence_threshold,
                            max_faces=max_faces, full_range=args.full_range, num_threads=args.threads, sex=args.sex)
    predictor = Predictor.from_bundle(args.bundle, options=opts)
    outdir.mkdir(parents=True, exist_ok=True)

    progress = _Progress(len(files) + len(bad), args.quiet)
    n_unreadable, n_noface, count = 0, 0, 0
    for a, why in bad:
        count += 1
        n_unreadable += 1
        progress.problem(a, why)
        progress.item(count, a, "skipped")
        if args.json:
            from .result_json import dumps, error_dict
            print(dumps(error_dict(a, why)), flush=True)
    for f, n in zip(files, names):
        count += 1
        t = time.perf_counter()
        try:
            nf = _predict_one(predictor, f, n, outdir, args, is_input)
        except (CranioError, OSError) as e:  # bad file, or a model failing on it: report and keep going
            n_unreadable += 1
            msg = str(e) if isinstance(e, CranioError) else f"{f}: {e.strerror or e}"
            progress.problem(str(f), msg)
            progress.item(count, f.name, "could not be read")
            if args.json:
                from .result_json import dumps, error_dict
                print(dumps(error_dict(str(f), msg)), flush=True)
            continue
        if nf == 0:
            n_noface += 1
        progress.item(count, f.name, f"{nf} face{'s' if nf != 1 else ''} ({(time.perf_counter() - t) * 1000:.0f} ms)")
    if not args.quiet:
        total = len(files) + len(bad)
        sys.stderr.write(f"cranio predict: {total - n_unreadable - n_noface}/{total} inputs with a face, "
                         f"{n_noface} without, {n_unreadable} unreadable; outputs in {outdir}\n")
    if n_unreadable:
        return EXIT_UNREADABLE
    if n_noface:
        return EXIT_NO_FACE
    return EXIT_OK


def _predict_one(predictor: Any, f: Path, name: str, outdir: Path, args: argparse.Namespace, is_input) -> int:
    from .image import load_image
    from .result_json import dumps, result_dict

    ext = args.format
    is_scan = f.suffix.lower() in SCAN_EXTS
    if is_scan:
        units = args.scan_units
        try:
            units = float(units)
        except ValueError:
            pass
        faces = predictor.predict_scan(f, units=units)
        image_size, rgb = None, None
    else:
        rgb = load_image(f)
        image_size = (rgb.shape[1], rgb.shape[0])
        faces = predictor.predict_rgb(rgb)

    def target(fname: str) -> Path:
        p = outdir / fname
        if is_input(p):
            raise OSError(f"refusing to overwrite input file {p}")
        return p

    outputs: List[Dict[str, Any]] = []
    for i, face in enumerate(faces):
        base = name if len(faces) == 1 else f"{name}.face{i}"
        rec: Dict[str, Any] = {}
        p = target(f"{base}.skull.{ext}")
        _write_atomic(p, face.skull.to_bytes(ext))
        rec["skull"] = p.name
        if args.parts:
            parts = {}
            for part, mesh in face.skull.split_parts().items():
                pp = target(f"{base}.skull.{part}.{ext}")
                _write_atomic(pp, mesh.to_bytes(ext))
                parts[part] = pp.name
            rec["parts"] = parts
        outputs.append(rec)
    extra: Dict[str, Any] = {}
    if args.overlay and rgb is not None:
        from .overlay import render_overlay
        import cv2
        img = render_overlay(rgb, faces, mode=args.overlay_mode)
        ok, buf = cv2.imencode(".png", img[:, :, ::-1])
        if not ok:
            raise OSError("PNG encoding failed")
        po = target(f"{name}.overlay.png")
        _write_atomic(po, buf.tobytes())
        extra["outputs"] = {"overlay": po.name}
    doc = result_dict(str(f), image_size, predictor.bundle, faces, outputs,
                      input_type="scan" if is_scan else "image", extra=extra)
    text = dumps(doc)
    _write_atomic(target(f"{name}.json"), (dumps(doc, indent=1) + "\n").encode("utf-8"))
    if args.json:
        print(text, flush=True)
    return len(faces)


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
    for key, m in models.items():
        out.append(f"  {key:<16} {m['file']:<22} {m['bytes'] / 1e6:8.3f} MB  sha256 {m['sha256'][:12]}…  "
                   f"licence: {m['license'] or '-'}")
        fmt = lambda ts: ", ".join(f"{t['name']} {t['dtype']}{t['shape']}" for t in ts)
        out.append(f"      in:  {fmt(m['inputs'])}")
        out.append(f"      out: {fmt(m['outputs'])}")
    out.append("arrays:")
    for key, a in arrays.items():
        out.append(f"  {key:<22} {a['dtype']:<8} {a['shape']}")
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
                      full_range=args.full_range)
    except FileNotFoundError as e:
        raise _UsageError(str(e)) from None
    print(json.dumps(r, indent=1) if args.json else format_bench(r))
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
