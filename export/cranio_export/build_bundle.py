"""Rebuild the default model bundle from the reference data in ../shared/data — the one command:

    python -m cranio_export.build_bundle --out sdk/cranio/models/default [--mobile sdk/cranio/models/mobile]

Stages (each cached under build/, rerun with --force [STAGE ...]):

1. vision     build/vision/{detector,detector_full,landmarker,landmarker_attention}.onnx   cranio_export.nets.export_vision
2. anatomy    build/anatomy/{template,population,skull_pca}.npz       cranio_export.anatomy.build
3. face_model build/anatomy/face_model.npz                          cranio_export.anatomy.face_model_build
4. face_fit   build/face_fit/face_fit.onnx                            cranio_export.face_fit.train
5. skull      build/skull/skull_{regressor,decoder}.onnx              cranio_export.skull.train
6. bundle     --out: manifest.json, models, raw arrays, NOTICE.txt    cranio_export.bundle_writer
7. mobile     --mobile: ORT-format reduced bundle                      cranio_export.mobile

``--from-checkpoints`` re-exports the skull ONNX files from the committed safetensors checkpoints in
export/checkpoints/ instead of retraining (the other stages keep their own caches / checkpoints).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .bundle_writer import CONTRACT_ARRAYS, CONTRACT_MODELS, smoke_run, write_bundle

REPO = Path(__file__).resolve().parents[2]
STAGES = ("vision", "anatomy", "face_model", "face_fit", "skull")
VERSION = "0.1.0"

DESCRIPTION = ("cranio default bundle: BlazeFace + MediaPipe Face Mesh (Apache-2.0 weights), a FLAME-style linear "
               "face model on the MediaPipe topology, a learned face fit, and a skull model. REFERENCE MODEL: the "
               "skull template is one real adult skull (BodyParts3D) and its variation is synthesised from published "
               "craniometric and soft-tissue statistics; it is not a clinically validated model and must not be "
               "used for diagnosis, surgery planning or identification.")


def shared_data() -> Path:
    env = os.environ.get("CRANIO_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


def _run(cmd: list[str], log) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "sdk"), str(REPO / "export"), env.get("PYTHONPATH", "")])
    log("$ " + " ".join(cmd))
    t = time.time()
    r = subprocess.run(cmd, cwd=REPO, env=env)
    if r.returncode != 0:
        raise RuntimeError(f"stage command failed with exit code {r.returncode}: {' '.join(cmd)}")
    log(f"  done in {time.time() - t:.0f} s")


def _fresh(outputs: list[Path], stage: str, force: set[str], inputs: list[Path] = ()) -> bool:
    """A cached stage is reused when forced not, all outputs exist and none is older than an input."""
    if stage in force or not all(p.is_file() for p in outputs):
        return False
    newest_in = max((p.stat().st_mtime for p in inputs if p.is_file()), default=0.0)
    return min(p.stat().st_mtime for p in outputs) >= newest_in


def build(out: Path, build_dir: Path, force: set[str], from_checkpoints: bool, mobile: Path | None,
          allow_incomplete: bool, skull_epochs: int, fitted_views: int = 2, log=print,
          base: Path | None = None, keep_vision: bool = False, replace: dict | None = None) -> dict:
    py = sys.executable
    # Only the canonical build refreshes the committed checkpoints; scratch builds leave them alone.
    canonical = build_dir.resolve() == (REPO / "build").resolve()
    vision, anatomy, face_fit_dir, skull = (build_dir / n for n in ("vision", "anatomy", "face_fit", "skull"))
    data = shared_data()
    if not data.is_dir():
        raise FileNotFoundError(f"{data}: reference data not found (set CRANIO_SHARED_DATA)")

    vis = {k: vision / f"{k}.onnx" for k in ("detector", "detector_full", "landmarker", "landmarker_attention")}
    if base is not None and keep_vision:
        vis = {}  # the base's vision models as they are
    elif not _fresh(list(vis.values()), "vision", force):
        from .nets.export_vision import export_all

        log("[vision] exporting BlazeFace + Face Mesh")
        vis = {k: Path(p) for k, p in export_all(vision).items()}
    if base is not None:
        models, arrays, nums, complete, base_manifest = _from_base(base, vis, log)
        for key, path in (replace or {}).items():  # --model KEY=PATH: e.g. a leaner re-export of the same weights
            log(f"[base] {key}: {path} in place of the base's")
            models[key] = Path(path)
        if from_checkpoints:  # and the skull decoder re-exported from its checkpoint (a decoder graph change)
            models["skull_decoder"] = _decoder_from_checkpoint(arrays, skull, log)
        extra = {}
        if (anatomy / "population.npz").is_file() and (anatomy / "face_model.npz").is_file():
            extra = _add_uncertainty(anatomy, anatomy / "face_model.npz", models, arrays, log)
        else:  # the base's SD arrays stay in `arrays`, and its manifest entry that describes them with them
            log(f"[uncertainty] {anatomy}: no anatomy build, the base's skull SD arrays (if any) are kept")
            entry = base_manifest.get("skull_uncertainty")
            extra = {"skull_uncertainty": entry} if entry is not None and "skull_sd_reg_mm" in arrays else {}
        return _write(out, mobile, build_dir, log, models, arrays, nums, complete, extra)
    anat = [anatomy / n for n in ("template.npz", "population.npz", "skull_pca.npz")]
    if not _fresh(anat, "anatomy", force):
        log("[anatomy] building template, population, skull PCA")
        _run([py, "-m", "cranio_export.anatomy.build", "--out", str(anatomy)], log)
    fm_npz = anatomy / "face_model.npz"
    if not _fresh([fm_npz], "face_model", force, [anatomy / "population.npz"]):
        log("[face_model] building the face model")
        _run([py, "-m", "cranio_export.anatomy.face_model_build", "--anatomy", str(anatomy), "--out", str(fm_npz)], log)
    ff = face_fit_dir / "face_fit.onnx"
    # --from-checkpoints always re-exports (seconds): a cached face_fit.onnx may be an older graph of
    # the same checkpoint (the lean export of #13), and the bundle must hold what the code exports.
    if from_checkpoints or not _fresh([ff], "face_fit", force, [fm_npz]):
        log("[face_fit] re-exporting from export/checkpoints" if from_checkpoints else "[face_fit] training the face fit")
        try:
            _run([py, "-m", "cranio_export.face_fit.train", "--face-model", str(fm_npz), "--population",
                  str(anatomy / "population.npz"), "--out", str(face_fit_dir)]
                 + (["--from-checkpoints"] if from_checkpoints else []) + ([] if canonical else ["--no-copy"]), log)
        except RuntimeError as e:
            if not allow_incomplete:
                raise
            log(f"[face_fit] FAILED ({e}); continuing without face_fit (bundle marked incomplete)")
    sk = {k: skull / f"{k}.onnx" for k in ("skull_regressor", "skull_decoder")}
    if from_checkpoints:
        from .skull.train import export_from_checkpoints

        log("[skull] re-exporting from export/checkpoints")
        export_from_checkpoints(REPO / "export" / "checkpoints", skull, VERSION)
    elif not _fresh(list(sk.values()), "skull", force, anat + [fm_npz, ff]):
        from .skull.train import run as train_skull

        log("[skull] training the skull regressor")
        train_skull(anatomy, fm_npz, skull, REPO / "export" / "checkpoints" if canonical else None, skull_epochs, 0,
                    0.0, VERSION, face_fit=ff if ff.is_file() and fitted_views > 0 else None,
                    fitted_views=fitted_views)

    models = {**vis, **sk}
    if ff.is_file():
        models["face_fit"] = ff
    models = {k: models[k] for k in CONTRACT_MODELS if k in models}
    arrays, nums = bundle_arrays(anatomy, fm_npz, skull)
    extra = _add_uncertainty(anatomy, fm_npz, models, arrays, log)
    complete = all(k in models for k in CONTRACT_MODELS) and all(k in arrays for k in CONTRACT_ARRAYS)
    if not complete and not allow_incomplete:
        raise RuntimeError(f"bundle incomplete: missing {[k for k in CONTRACT_MODELS if k not in models]}")
    return _write(out, mobile, build_dir, log, models, arrays, nums, complete, extra)


def _add_uncertainty(anatomy: Path, fm_npz: Path, models: dict, arrays: dict, log) -> dict:
    """Per-vertex skull SD (skull/uncertainty.py) of these models, fitted on the validation split, added to
    ``arrays``; returns the manifest's extra entry (none without a face_fit, which it needs)."""
    if "face_fit" not in models:
        return {}
    from .skull.uncertainty import Chain
    from .skull.uncertainty import build as build_uncertainty

    unc = build_uncertainty(Chain(anatomy, fm_npz, models["skull_regressor"], models["skull_decoder"],
                                  models["face_fit"]), log=log)
    arrays.update(unc.arrays())
    return {"skull_uncertainty": unc.manifest()}


def _from_base(base: Path, vision: dict, log) -> tuple[dict, dict, dict, bool, dict]:
    """Every model and array of an existing bundle, with the vision models replaced by `vision`.

    For refreshing the vision stage while the anatomy stages are not built here (the population takes
    hours on a small machine): the base bundle is validated (checksums, shapes) and its other files are
    copied unchanged.
    """
    from cranio.bundle import Bundle

    b = Bundle.load(base)                          # refuses a tampered or incomplete base
    man = b.manifest
    models = {k: Path(base) / e["file"] for k, e in man["models"].items()}
    models.update(vision)
    models = {k: models[k] for k in CONTRACT_MODELS if k in models}
    arrays = {k: np.asarray(v) for k, v in b.arrays.items() if k != "face_flip"}  # no longer shipped
    nums = {k: int(man[k]) for k in ("num_shape", "num_expression", "num_skull_coeffs")}
    log(f"[base] {base}: {sorted(set(models) - set(vision))} and all arrays taken unchanged"
        + ("; vision models rebuilt" if vision else ""))
    return models, arrays, nums, bool(man.get("complete", True)), man


def _decoder_from_checkpoint(arrays: dict, skull: Path, log) -> Path:
    """skull_decoder.onnx exported from export/checkpoints, refused unless it decodes the base bundle's
    skull topology (the same parts per vertex and faces)."""
    from .skull.onnx_export import export_decoder
    from .skull.train import DECODER_CKPT, decoder_from_arrays, load_decoder_arrays

    d = load_decoder_arrays(REPO / "export" / "checkpoints" / DECODER_CKPT)
    if not (np.array_equal(np.asarray(d["parts"], np.uint8), arrays["skull_parts"])
            and np.array_equal(np.asarray(d["faces"], np.uint32), arrays["skull_faces"])):
        raise RuntimeError(f"export/checkpoints/{DECODER_CKPT}: its skull topology differs from the base bundle's")
    log("[skull] re-exporting skull_decoder from export/checkpoints (the rest from the base)")
    return export_decoder(decoder_from_arrays(d), skull / "skull_decoder.onnx", VERSION)


def _write(out: Path, mobile: Path | None, build_dir: Path, log, models: dict, arrays: dict, nums: dict,
           complete: bool, extra: dict | None = None) -> dict:
    from .person_model import measure, with_person_model

    ff = models.get("face_fit")
    arrays, extra = with_person_model(arrays, extra, ff, log)

    def write() -> Path:
        return write_bundle(out, models=models, arrays=arrays, name="default", version=VERSION, extra=extra,
                            description=DESCRIPTION, licenses=licenses_for(models, arrays), complete=complete, **nums)

    mpath = write()
    # a face_fit without a measured multi-view error model: measure it on the bundle just written, write again
    if ff is not None and "person_model" not in extra and measure(out, build_dir / "anatomy",
                                                                  build_dir / "multiview_default.md", log):
        arrays, extra = with_person_model(arrays, extra, ff, log)
        mpath = write()
    shapes = smoke_run(out)
    size = sum(p.stat().st_size for p in out.iterdir())
    log(f"[bundle] {mpath} ({size / 2 ** 20:.2f} MiB, {'complete' if complete else 'INCOMPLETE'}); "
        f"{len(shapes)} model runs at N=1,3 ok")
    result = {"manifest": str(mpath), "bytes": size, "complete": complete}
    if mobile is not None:
        from .mobile import build_mobile_bundle

        result["mobile"] = build_mobile_bundle(out, mobile, build_dir / "mobile_work", log=log)
    return result


def bundle_arrays(anatomy: Path, fm_npz: Path, skull: Path) -> tuple[dict, dict]:
    from .skull.train import DECODER_CKPT, load_decoder_arrays

    dec = load_decoder_arrays(skull / DECODER_CKPT)
    with np.load(fm_npz, allow_pickle=False) as z:
        fm = {k: z[k] for k in ("mean", "shape_basis", "expression_basis", "jaw_weights", "jaw_hinge", "faces")}
    if not np.allclose(fm["jaw_hinge"], dec["jaw_hinge"], atol=1e-5):
        raise RuntimeError(f"jaw hinge differs between face model {fm['jaw_hinge'].tolist()} and skull decoder "
                           f"{dec['jaw_hinge'].tolist()}: rebuild with --force skull")
    arrays = {
        "skull_faces": dec["faces"].astype(np.uint32), "skull_parts": dec["parts"].astype(np.uint8),
        "face_faces": fm["faces"].astype(np.uint32),
        "face_mean": fm["mean"].astype(np.float32), "face_shape_basis": fm["shape_basis"].astype(np.float32),
        "face_expression_basis": fm["expression_basis"].astype(np.float32),
        "face_jaw_weights": fm["jaw_weights"].astype(np.float32), "jaw_hinge": fm["jaw_hinge"].astype(np.float32),
    }
    nums = {"num_shape": int(fm["shape_basis"].shape[0]), "num_expression": int(fm["expression_basis"].shape[0]),
            "num_skull_coeffs": int(dec["basis"].shape[0])}
    return arrays, nums


def licenses_for(models: dict, arrays: dict) -> list[dict]:
    """Licence entries from each model's own metadata_props, plus the raw arrays' sources."""
    import onnx

    by_key: dict[tuple, list] = {}
    for key, path in models.items():
        meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
        lic = meta.get("license")
        if not lic:
            raise RuntimeError(f"{path}: model '{key}' has no 'license' in metadata_props")
        by_key.setdefault((lic, meta.get("credit", "")), []).append(f"{key}{Path(path).suffix}")
    out = [{"component": "models: " + ", ".join(f.rsplit('.', 1)[0] for f in files), "files": sorted(files),
            "license": lic, "credit": credit, "url": _url(lic)} for (lic, credit), files in by_key.items()]
    skull_files = [f"{k}.{'u32' if k == 'skull_faces' else 'u8'}" for k in ("skull_faces", "skull_parts") if k in arrays]
    skull_files += [f"{k}.f32" for k in ("skull_sd_reg_mm", "skull_sd_fit_mm") if k in arrays]
    out.append({"component": "skull mesh topology and part labels" + (", per-vertex SD" if len(skull_files) > 2 else ""),
                "files": skull_files,
                "license": "CC-BY-SA-2.1-JP",
                "credit": "Derived from BodyParts3D, (c) The Database Center for Life Science, licensed under CC "
                          "Attribution-Share Alike 2.1 Japan.", "url": _url("CC-BY-SA")})
    person_files = sorted(f"{k}.f32" for k in arrays if k.startswith("person_"))
    if person_files:
        out.append({"component": "multi-view error model (face_fit shape error covariances, SD ratios)",
                    "files": person_files, "license": "CC-BY-SA-2.1-JP",
                    "credit": "Measured on the cranio synthetic population derived from BodyParts3D, (c) The Database "
                              "Center for Life Science, CC Attribution-Share Alike 2.1 Japan.", "url": _url("CC-BY-SA")})
    face_files = sorted(f"{k}.{'u32' if k == 'face_faces' else 'f32'}"
                        for k in arrays if k.startswith("face_") or k == "jaw_hinge")
    out.append({"component": "face model arrays (topology, mean, bases, jaw weights, hinge)", "files": face_files,
                "license": "Apache-2.0 (MediaPipe canonical face mesh topology) and CC-BY-SA-2.1-JP (shape basis and "
                           "hinge derived from the BodyParts3D-based reference population)",
                "credit": "MediaPipe canonical face model, Google LLC, Apache-2.0 (via py-feat 2.1.5). BodyParts3D, (c) "
                          "The Database Center for Life Science, CC Attribution-Share Alike 2.1 Japan.",
                "url": _url("CC-BY-SA") + " " + _url("Apache")})
    return out


def _url(lic: str) -> str:
    if "BY-SA" in lic:
        return "https://creativecommons.org/licenses/by-sa/2.1/jp/deed.en"
    if "Apache" in lic:
        return "https://www.apache.org/licenses/LICENSE-2.0"
    return ""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=REPO / "sdk" / "cranio" / "models" / "default")
    ap.add_argument("--build", type=Path, default=REPO / "build", help="stage cache directory")
    ap.add_argument("--force", nargs="*", default=None, metavar="STAGE",
                    help=f"rerun stages (all if none named): {', '.join(STAGES)}")
    ap.add_argument("--from-checkpoints", action="store_true",
                    help="re-export ONNX from committed checkpoints instead of retraining")
    ap.add_argument("--mobile", type=Path, default=None, help="also write the mobile bundle here")
    ap.add_argument("--allow-incomplete", action="store_true",
                    help="write a bundle marked complete=false if a stage (face_fit) is unavailable")
    ap.add_argument("--base", type=Path, default=None,
                    help="take every stage but vision from this existing bundle (e.g. the committed one) "
                         "instead of building it; the written bundle replaces only the vision models "
                         "(and, with --from-checkpoints, the skull decoder re-exported from its checkpoint)")
    ap.add_argument("--keep-vision", action="store_true",
                    help="with --base: keep the base's vision models too (e.g. to refresh only the multi-view error "
                         "model from sdk/cranio/person_data; with a --build without anatomy the SD arrays are kept)")
    ap.add_argument("--model", action="append", default=[], metavar="KEY=PATH",
                    help="with --base: this ONNX file as bundle model KEY (e.g. face_fit=build/x/face_fit.onnx); a "
                         "face_fit needs its multi-view error model in sdk/cranio/person_data (measured, or "
                         "`python -m cranio_export.person_model` for a re-export with bitwise the same outputs)")
    ap.add_argument("--skull-epochs", type=int, default=300)
    ap.add_argument("--skull-fitted-views", type=int, default=2,
                    help="synthetic photos per subject fitted by face_fit and added to the skull training (0: off)")
    a = ap.parse_args(argv)
    force = set(STAGES) if a.force is not None and not a.force else set(a.force or [])
    bad = force - set(STAGES)
    if bad:
        ap.error(f"unknown stage(s) {sorted(bad)}; stages are {STAGES}")
    import torch

    torch.set_num_threads(1)
    if a.keep_vision and a.base is None:
        ap.error("--keep-vision needs --base")
    replace = {}
    for item in a.model:
        key, sep, path = item.partition("=")
        if not sep or key not in CONTRACT_MODELS or not Path(path).is_file():
            ap.error(f"--model {item!r}: expected KEY=PATH with KEY one of {list(CONTRACT_MODELS)} and PATH a file")
        replace[key] = Path(path)
    if replace and a.base is None:
        ap.error("--model needs --base")
    if a.base is not None and a.base.resolve() == a.out.resolve():
        ap.error("--base must differ from --out (copy the bundle first: --out overwrites its folder)")
    res = build(a.out, a.build, force, a.from_checkpoints, a.mobile, a.allow_incomplete, a.skull_epochs,
                a.skull_fitted_views, base=a.base, keep_vision=a.keep_vision, replace=replace)
    print(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
