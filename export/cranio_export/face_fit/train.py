"""Train the learned face fit, compare it with the closed form, export the winner to face_fit.onnx.

    python -m cranio_export.face_fit.train --face-model build/anatomy/face_model.npz \
        --population build/anatomy/population.npz --out build/face_fit

Identities follow the population's own split (0 train, 1 val, 2 test): the regressor trains on
train-split identities (plus draws from the shape prior), the closed form's prior strength is
tuned on val-split identities, and both are reported on test-split identities. The learned fit
becomes the default only if it beats the closed form on the test set (lower mean face vertex error
and lower shape-coefficient error); otherwise the closed form is exported.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from cranio.mesh import vertex_normals

from .closed_form import ClosedFormConfig, ClosedFormFit
from .evaluate import errors, summarise
from .export import base_metadata, export, parity
from .face_model_arrays import FaceDecoder, FaceModelArrays
from .regressor import FaceFitRegressor, RegressorConfig
from .synthetic import SyntheticConfig, SyntheticFaces

REPO = Path(__file__).resolve().parents[3]
CHECKPOINTS = REPO / "export" / "checkpoints"


def load_inputs(face_model: Path, population: Path | None):
    """Face model arrays, mean-face normals, and identity shape coefficients per split."""
    arrays = FaceModelArrays.load(face_model)
    normals, splits = None, {}
    if face_model.suffix == ".npz":
        with np.load(face_model, allow_pickle=False) as z:
            if "faces" in z.files:
                normals = vertex_normals(arrays.mean.astype(np.float64), z["faces"].astype(np.int64))
            subject_shape = z["subject_shape"].astype(np.float32) if "subject_shape" in z.files else None
            own_split = z["split"].astype(np.int64) if "split" in z.files else None
        if population is None and own_split is not None and subject_shape is not None:
            splits = {name: subject_shape[own_split == i] for i, name in enumerate(("train", "val", "test"))}
        if population is not None:
            with np.load(population, allow_pickle=False) as p:
                if "split" not in p.files:
                    raise KeyError(f"{population}: no 'split' array (0 train, 1 val, 2 test)")
                split = p["split"].astype(np.int64)
            if subject_shape is None:
                raise KeyError(f"{face_model}: no 'subject_shape' array to take identities from")
            if len(split) != len(subject_shape):
                raise ValueError(f"{population}: split has {len(split)} subjects, {face_model} "
                                 f"subject_shape has {len(subject_shape)}")
            splits = {name: subject_shape[split == i] for i, name in enumerate(("train", "val", "test"))}
    return arrays, normals, splits


def fixed_set(dec, normals, identities, n, seed, cfg=SyntheticConfig()):
    """A reproducible evaluation set; identities, if given, come only from that pool."""
    syn = SyntheticFaces(dec, replace(cfg, p_pool=1.0) if identities is not None else cfg, identities, normals)
    return syn.sample(n, torch.Generator().manual_seed(seed))


@torch.no_grad()
def run_fit(fitter, landmarks, chunk=256):
    outs = [fitter(landmarks[i:i + chunk]) for i in range(0, len(landmarks), chunk)]
    return {k: torch.cat([o[k] for o in outs]) for k in outs[0]}


def tune_closed_form(arrays, dec, val, log) -> ClosedFormConfig:
    best = None
    for noise_mm in (1.0, 2.0, 4.0, 8.0, 16.0):
        for robust_mm in (3.0,):
            cfg = ClosedFormConfig(noise_mm=noise_mm, robust_mm=robust_mm)
            s = summarise(errors(dec, run_fit(ClosedFormFit(arrays, cfg), val["landmarks"]), val))
            log(f"  closed form noise_mm={noise_mm} robust_mm={robust_mm}: vertex {s['vertex_mm']:.3f} mm, "
                f"shape {s['shape_rmse']:.3f}")
            if best is None or s["vertex_mm"] < best[0]:
                best = (s["vertex_mm"], cfg)
    return best[1]


def train_regressor(arrays, dec, normals, train_ids, val, samples, batch, seed, log,
                    hidden=512, layers=3) -> FaceFitRegressor:
    torch.manual_seed(seed)
    model = FaceFitRegressor(RegressorConfig(arrays.num_shape, arrays.num_expression, hidden, layers), arrays)
    syn = SyntheticFaces(dec, SyntheticConfig(), train_ids, normals)
    gen = torch.Generator().manual_seed(seed + 1)
    steps = max(1, samples // batch)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=2e-3, total_steps=steps, pct_start=0.1)
    t0 = time.time()
    for step in range(steps):
        with torch.no_grad():
            b = syn.sample(batch, gen)
        out = model(b["landmarks"])
        loss = regression_loss(dec, out, b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        sched.step()
        if step % 100 == 0 or step == steps - 1:
            model.eval()
            s = summarise(errors(dec, run_fit(model, val["landmarks"]), val))
            model.train()
            log(f"  step {step}/{steps} loss {loss.item():.4f} val vertex {s['vertex_mm']:.3f} mm "
                f"shape {s['shape_rmse']:.3f} rot {s['rotation_deg']:.2f} deg ({time.time() - t0:.0f}s)")
    return model.eval()


def regression_loss(dec, out, b):
    v_fit = dec(out["shape"], out["expression"], out["jaw"])
    v_true = dec(b["shape"], b["expression"], b["jaw"])
    vertex = (v_fit - v_true).pow(2).sum(-1).mean() / 4.0           # (2 mm)^2 units
    shape = (out["shape"] - b["shape"]).pow(2).mean()
    expr = (out["expression"] - b["expression"]).pow(2).mean()
    jaw = ((out["jaw"] - b["jaw"]) / 0.05).pow(2).mean()
    rot = (out["rotation_matrix"] - b["rotation_matrix"]).pow(2).sum((1, 2)).mean() / (math.radians(2) ** 2)
    scale = (torch.log(out["scale"] / b["scale"]) / 0.02).pow(2).mean()
    trans = (((out["translation"] - b["translation"])[:, :2] / b["iod_px"][:, None]) / 0.02).pow(2).mean()
    return vertex + shape + 0.5 * expr + 0.2 * jaw + 0.2 * rot + 0.1 * scale + 0.1 * trans


def choose(learned: dict, closed: dict) -> tuple[str, str]:
    wins = learned["vertex_mm"] < closed["vertex_mm"] and learned["shape_rmse"] < closed["shape_rmse"]
    why = (f"held-out test identities: learned vertex {learned['vertex_mm']:.3f} mm / shape RMSE "
           f"{learned['shape_rmse']:.3f} vs closed form {closed['vertex_mm']:.3f} mm / {closed['shape_rmse']:.3f}")
    return ("learned" if wins else "closed_form"), ("learned beats closed form: " if wins else
                                                    "learned does not beat closed form: ") + why


def export_from_checkpoints(folder: Path, face_model: Path, out: Path) -> int:
    from . import checkpoint

    ck = checkpoint.load(folder)
    arrays = FaceModelArrays.load(face_model)
    for k, v in arrays.as_dict().items():
        ref = ck.arrays.as_dict()[k]
        if v.shape != ref.shape or not np.allclose(v, ref, atol=1e-6):
            raise ValueError(f"{face_model}: array {k!r} differs from the one the committed face fit in "
                             f"{folder} was trained on; retrain (python -m cranio_export.face_fit.train)")
    ev_path = folder / "face_fit_eval.json"
    if not ev_path.is_file():
        raise FileNotFoundError(f"{ev_path}: missing (records which method is the default)")
    ev = json.loads(ev_path.read_text())
    method = ev["method"]
    chosen = ck.learned if method == "learned" else ck.closed_form
    meta = default_metadata(arrays, method, ev["selection"], ck.closed_form.cfg, ck.learned.cfg)
    path = export(chosen, out / "face_fit.onnx", meta)
    (out / "face_fit_eval.json").write_text(json.dumps(ev, indent=2))
    print(f"wrote {path} ({method}, from {folder})")
    return 0


def default_metadata(arrays, method, why, cf_cfg, reg_cfg) -> dict[str, str]:
    meta = base_metadata(arrays.num_shape, arrays.num_expression, method,
                         "Face fit: 468 MediaPipe landmarks (image px) -> face model shape, expression, jaw "
                         "and weak-perspective pose")
    meta["selection"] = why
    meta["closed_form_config"] = json.dumps(asdict(cf_cfg), sort_keys=True)
    if method == "learned":
        meta["regressor_config"] = json.dumps(reg_cfg.to_dict(), sort_keys=True)
    return meta


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--face-model", type=Path, required=True, help="face_model.npz from the anatomy build")
    ap.add_argument("--population", type=Path,
                    help="population.npz (split: 0 train, 1 val, 2 test); default: next to --face-model")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--samples", type=int, default=160_000, help="synthetic training samples (on the fly)")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--val", type=int, default=1000)
    ap.add_argument("--test", type=int, default=3000)
    ap.add_argument("--hidden", type=int, default=256, help="width of the MLP (256: the committed default, 2.3 MB fp16 on mobile)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-copy", action="store_true", help="do not copy checkpoints to export/checkpoints/")
    ap.add_argument("--from-checkpoints", nargs="?", const=CHECKPOINTS, type=Path, metavar="DIR",
                    help="no training: export face_fit.onnx from the committed checkpoints (default "
                         "export/checkpoints/), checking they belong to --face-model")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.population is None and (args.face_model.parent / "population.npz").is_file():
        args.population = args.face_model.parent / "population.npz"
    if args.from_checkpoints is not None:
        return export_from_checkpoints(args.from_checkpoints, args.face_model, args.out)
    log_f = open(args.out / "train.log", "w")

    def log(msg):
        print(msg, flush=True)
        log_f.write(msg + "\n")

    arrays, normals, splits = load_inputs(args.face_model, args.population)
    dec = FaceDecoder(arrays)
    log(f"face model K={arrays.num_shape} E={arrays.num_expression}; identities per split: "
        f"{ {k: len(v) for k, v in splits.items()} or 'none (prior draws only)'}")
    val = fixed_set(dec, normals, splits.get("val"), args.val, seed=1000 + args.seed)
    test = fixed_set(dec, normals, splits.get("test"), args.test, seed=2000 + args.seed)

    log("tuning the closed form's prior on val:")
    cf_cfg = tune_closed_form(arrays, dec, val, log)
    closed = ClosedFormFit(arrays, cf_cfg)
    log(f"training the regressor on {args.samples} synthetic samples:")
    reg = train_regressor(arrays, dec, normals, splits.get("train"), val, args.samples, args.batch,
                          args.seed, log, hidden=args.hidden)

    res = {}
    for name, fitter in (("closed_form", closed), ("learned", reg)):
        res[name] = summarise(errors(dec, run_fit(fitter, test["landmarks"]), test))
        log(f"test {name}: " + ", ".join(f"{k} {v:.4f}" for k, v in res[name].items()))
    method, why = choose(res["learned"], res["closed_form"])
    log(f"default: {method} ({why})")

    from safetensors.torch import save_file
    reg_meta = {"config": json.dumps(reg.cfg.to_dict())}
    save_file({k: v.contiguous() for k, v in reg.state_dict().items()}, str(args.out / "face_fit_regressor.safetensors"),
              metadata=reg_meta)
    extra = {}
    if normals is not None:
        extra["normals"] = torch.from_numpy(normals.astype(np.float32))
    if splits.get("test") is not None and len(splits["test"]):
        extra["test_identities"] = torch.from_numpy(np.ascontiguousarray(splits["test"], dtype=np.float32))
    save_file({k: torch.from_numpy(v) for k, v in arrays.as_dict().items()} | extra,
              str(args.out / "face_fit_face_model.safetensors"),
              metadata={"closed_form_config": json.dumps(asdict(cf_cfg)), "source": str(args.face_model)})
    chosen = reg if method == "learned" else closed
    meta = default_metadata(arrays, method, why, cf_cfg, reg.cfg)
    onnx_path = export(chosen, args.out / "face_fit.onnx", meta)
    par = parity(chosen, onnx_path, test["landmarks"][:64])
    log(f"torch vs onnx (max abs / max(1, max|out|)): {par}")
    evaluation = {"method": method, "selection": why, "test": res, "closed_form_config": asdict(cf_cfg),
                  "regressor_config": reg.cfg.to_dict(), "samples": args.samples, "parity": par,
                  "identities": {k: int(len(v)) for k, v in splits.items()},
                  "face_model": str(args.face_model), "population": str(args.population)}
    (args.out / "face_fit_eval.json").write_text(json.dumps(evaluation, indent=2))
    if not args.no_copy:
        CHECKPOINTS.mkdir(parents=True, exist_ok=True)
        for f in ("face_fit_regressor.safetensors", "face_fit_face_model.safetensors"):
            shutil.copy2(args.out / f, CHECKPOINTS / f)
        (CHECKPOINTS / "face_fit_eval.json").write_text(json.dumps(evaluation, indent=2))
    log(f"wrote {onnx_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
