"""Train the skull regressor and its linear baselines on the synthetic paired population; export ONNX.

    python -m cranio_export.skull.train --anatomy build/anatomy \
        --face-model build/anatomy/face_model.npz --out build/skull [--checkpoints export/checkpoints]

Inputs (docs/contract.md and the anatomy build): population.npz (skull_vertices [S,V,3], sex [S],
split [S] 0 train / 1 validation / 2 test), skull_pca.npz (mean, components, sd), template.npz
(faces, parts) and face_model.npz (subject_shape [S,K], jaw_hinge). Targets are the closed-form PCA
projections of each subject's skull. Outputs in --out: skull_regressor.onnx, skull_decoder.onnx, the
safetensors checkpoints (also copied to --checkpoints), baselines.npz and train_report.json.
``--from-checkpoints DIR`` skips training and re-exports the ONNX files from committed checkpoints.
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file as load_np
from safetensors.numpy import save_file as save_np
from safetensors.torch import load_file as load_torch
from safetensors.torch import save_file as save_torch

from . import baselines
from .clearance import TABLE_KEYS, TABLE_SUBJECTS, build_tables
from .decoder import SkullDecoder, check_pca, project_numpy
from .onnx_export import export_decoder, export_regressor
from .regressor import RegressorConfig, SkullRegressor

REGRESSOR_CKPT = "skull_regressor.safetensors"
DECODER_CKPT = "skull_decoder.safetensors"
HELDOUT_SMALL = "skull_heldout_small.npz"
HELDOUT_SMALL_N = 40


def _load_npz(path: Path, keys: set[str]) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found")
    with np.load(path, allow_pickle=False) as z:
        missing = keys - set(z.files)
        if missing:
            raise ValueError(f"{path}: missing arrays {sorted(missing)} (has {sorted(z.files)})")
        return {k: z[k] for k in z.files}


@dataclass
class SkullData:
    shape: np.ndarray  # [S,K] face identity coefficients
    sex: np.ndarray  # [S] 1 male / 0 female
    coeffs: np.ndarray  # [S,50] skull PCA coefficients (SD units)
    split: np.ndarray  # [S] 0 train, 1 val, 2 test
    skull_vertices: np.ndarray  # [S,V,3]
    pca: dict  # mean, components, sd
    template: dict  # vertices, faces, parts, landmark_names, landmark_ids
    hinge: np.ndarray  # [2,3]

    def part(self, split: int):
        m = self.split == split
        return self.shape[m], self.sex[m], self.coeffs[m]


def load_data(anatomy: Path, face_model: Path) -> SkullData:
    pop = _load_npz(anatomy / "population.npz", {"skull_vertices", "sex", "split"})
    pca = _load_npz(anatomy / "skull_pca.npz", {"mean", "components", "sd"})
    tpl = _load_npz(anatomy / "template.npz", {"vertices", "faces", "parts", "landmark_names", "landmark_ids"})
    fm = _load_npz(face_model, {"subject_shape", "jaw_hinge"})
    sv = pop["skull_vertices"]
    s = sv.shape[0]
    if fm["subject_shape"].shape[0] != s:
        raise ValueError(f"{face_model}: subject_shape has {fm['subject_shape'].shape[0]} rows, population has {s}")
    check_pca(pca["mean"], pca["components"], pca["sd"], tpl["parts"], fm["jaw_hinge"])
    coeffs = project_numpy(pca["mean"], pca["components"][:50], pca["sd"][:50], sv)
    return SkullData(shape=fm["subject_shape"].astype(np.float64), sex=pop["sex"].astype(np.float64).reshape(-1),
                     coeffs=coeffs, split=pop["split"].astype(np.int64).reshape(-1), skull_vertices=sv,
                     pca={"mean": pca["mean"], "components": pca["components"][:50], "sd": pca["sd"][:50]},
                     template=tpl, hinge=fm["jaw_hinge"].astype(np.float64))


def vertex_rms_mm(pred: np.ndarray, true: np.ndarray, sd: np.ndarray, num_vertices: int) -> float:
    """RMS per-vertex displacement (mm) implied by a coefficient error (orthonormal components)."""
    d = (np.asarray(pred) - np.asarray(true)) * np.asarray(sd)[None]
    return float(np.sqrt((d ** 2).sum(1).mean() / num_vertices))


def train_regressor(shape_tr, sex_tr, y_tr, shape_va, sex_va, y_va, sd, *, config: RegressorConfig | None = None,
                    epochs: int = 300, lr: float = 1e-3, weight_decay: float = 1e-4, batch: int = 64,
                    sex_mask_prob: float = 0.3, input_noise: float = 0.0, seed: int = 0,
                    log=print) -> tuple[SkullRegressor, dict]:
    """Fit the residual MLP; linear head starts at ridge, best validation state is kept.

    Loss is the coefficient MSE weighted by sd² — proportional to the mean squared vertex error in mm.
    Sex is replaced by 0.5 (unknown) with probability ``sex_mask_prob`` so the unknown case works.
    ``input_noise`` (SD units of the shape coefficients) trains for noisy fitted shapes.
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    k = shape_tr.shape[1]
    config = config or RegressorConfig(num_shape=k)
    model = SkullRegressor(config)
    mu, sigma = shape_tr.mean(0), shape_tr.std(0) + 1e-6
    model.set_input_stats(torch.tensor(mu, dtype=torch.float32), torch.tensor(sigma, dtype=torch.float32))
    # The linear head starts at the best linear baseline on validation (ridge or PLS, both fitted in
    # mm-weighted coefficient space on known + unknown-sex copies), so the residual MLP starts where
    # the best linear map is and early stopping keeps only what validation calls an improvement.
    sex_aug = np.concatenate([sex_tr, np.full_like(sex_tr, 0.5)])
    x_aug = baselines.features(np.concatenate([shape_tr, shape_tr]), sex_aug, mu, sigma)
    x_va_feat = baselines.features(shape_va, sex_va, mu, sigma)
    y_aug = np.concatenate([y_tr, y_tr]) * sd
    lin = [baselines.select_ridge(x_aug, y_aug, x_va_feat, y_va * sd)[0],
           baselines.select_pls(x_aug, y_aug, x_va_feat, y_va * sd)[0]]
    init = min(lin, key=lambda m_: float(np.mean((m_.predict(x_va_feat) - y_va * sd) ** 2)))
    with torch.no_grad():
        model.linear.weight.copy_(torch.tensor((init.coef / sd).T, dtype=torch.float32))
        model.linear.bias.copy_(torch.tensor(init.intercept / sd, dtype=torch.float32))
    w = torch.tensor(sd ** 2 / np.mean(sd ** 2), dtype=torch.float32)
    xs, xsex, ys = (torch.tensor(a, dtype=torch.float32) for a in (shape_tr, sex_tr.reshape(-1, 1), y_tr))
    vs, vsex = torch.tensor(shape_va, dtype=torch.float32), torch.tensor(sex_va.reshape(-1, 1), dtype=torch.float32)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    steps_per_epoch = int(np.ceil(len(xs) / batch))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs * steps_per_epoch, pct_start=0.1)
    v = sd.shape[0]

    def val_rms() -> float:
        model.eval()
        with torch.no_grad():
            p = model(vs, vsex).numpy()
        model.train()
        return float(np.sqrt((((p - y_va) * sd) ** 2).sum(1).mean()))

    best = (val_rms(), {k_: t.clone() for k_, t in model.state_dict().items()}, 0)
    history = {"init_val": best[0], "val": []}
    sigma_t = torch.tensor(sigma, dtype=torch.float32)
    model.train()
    for ep in range(epochs):
        perm = torch.from_numpy(rng.permutation(len(xs)))
        for i in range(steps_per_epoch):
            idx = perm[i * batch:(i + 1) * batch]
            s_b, sex_b, y_b = xs[idx], xsex[idx].clone(), ys[idx]
            mask = torch.from_numpy(rng.random(len(idx)) < sex_mask_prob)
            sex_b[mask] = 0.5
            if input_noise > 0:
                s_b = s_b + input_noise * sigma_t * torch.randn_like(s_b)
            loss = (((model(s_b, sex_b) - y_b) ** 2) * w).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        r = val_rms()
        history["val"].append(r)
        if r < best[0]:
            best = (r, {k_: t.clone() for k_, t in model.state_dict().items()}, ep + 1)
        if (ep + 1) % 50 == 0:
            log(f"epoch {ep + 1}: val coeff-RMS(mm·√V) {r:.3f}, best {best[0]:.3f} @ {best[2]}")
    model.load_state_dict(best[1])
    model.eval()
    history.update(best_val=best[0], best_epoch=best[2], linear_init=f"{init.name} ({init.hyper:g})")
    del v
    return model, history


def save_regressor(model: SkullRegressor, path: Path, meta: dict | None = None) -> Path:
    md = {"config": json.dumps(model.config.to_dict(), sort_keys=True)}
    md.update({k: json.dumps(v, sort_keys=True) for k, v in (meta or {}).items()})
    save_torch({k: t.contiguous() for k, t in model.state_dict().items()}, str(path), metadata=md)
    return path


def load_regressor(path: str | Path) -> SkullRegressor:
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: skull regressor checkpoint not found")
    with safe_open(str(path), framework="pt") as f:
        md = f.metadata() or {}
    if "config" not in md:
        raise ValueError(f"{path}: not a skull regressor checkpoint (no 'config' metadata)")
    model = SkullRegressor(RegressorConfig.from_dict(json.loads(md["config"])))
    model.load_state_dict(load_torch(str(path)))
    return model.eval()


def save_decoder(path: Path, decoder: SkullDecoder, faces) -> Path:
    """The decoder's exact weights (float16 basis as exported, skin-clearance tables) + mesh topology, non-pickle."""
    arrays = {"mean": decoder.mean.numpy().reshape(-1, 3), "basis": decoder.basis_numpy(),
              "parts": decoder.parts,
              "faces": np.asarray(faces, np.uint32),
              "jaw_hinge": np.stack([decoder.hinge_point.numpy(), decoder.hinge_axis.numpy()]),
              **(decoder.clearance_tables or {})}
    # safetensors.numpy writes an array's memory as it lies: a Fortran-ordered array (the template's
    # faces come out of the remesher that way) is stored transposed and read back scrambled. That is
    # what broke every shipped skull mesh (issue #19): C order for everything.
    save_np({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(path), metadata={"kind": "skull_decoder"})
    return path


def load_decoder_arrays(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: skull decoder checkpoint not found")
    d = load_np(str(path))
    missing = {"mean", "basis", "parts", "faces", "jaw_hinge"} - set(d)
    if missing:
        raise ValueError(f"{path}: missing tensors {sorted(missing)}")
    return d


def decoder_from_arrays(d: dict) -> SkullDecoder:
    tables = {k: d[k] for k in TABLE_KEYS} if all(k in d for k in TABLE_KEYS) else None
    return SkullDecoder(d["mean"], d["basis"], d["parts"], d["jaw_hinge"], clearance=tables)


def clearance_tables(data: SkullData, face_model: Path) -> dict:
    """Skin-clearance tables from the first TABLE_SUBJECTS training pairs: true skull and the face
    model's reconstruction of that subject's face (what the decoder clears against at run time)."""
    fm = _load_npz(face_model, {"mean", "shape_basis", "jaw_weights", "faces"})
    tr = np.flatnonzero(data.split == 0)[:TABLE_SUBJECTS]
    faces = fm["mean"][None].astype(np.float64) + np.einsum(
        "nk,kvc->nvc", data.shape[tr], fm["shape_basis"].astype(np.float64))
    return build_tables(data.pca["mean"], data.skull_vertices[tr], faces, fm["mean"], fm["shape_basis"],
                        fm["jaw_weights"], fm["faces"])


def export_from_checkpoints(ckpt_dir: Path, out: Path, version: str = "0.1.0") -> dict:
    out.mkdir(parents=True, exist_ok=True)
    reg = load_regressor(ckpt_dir / REGRESSOR_CKPT)
    dec = decoder_from_arrays(load_decoder_arrays(ckpt_dir / DECODER_CKPT))
    return {"skull_regressor": export_regressor(reg, out / "skull_regressor.onnx", version),
            "skull_decoder": export_decoder(dec, out / "skull_decoder.onnx", version)}


def run(anatomy: Path, face_model: Path, out: Path, checkpoints: Path | None, epochs: int, seed: int,
        input_noise: float, version: str = "0.1.0", face_fit: Path | None = None, fitted_views: int = 2) -> dict:
    torch.set_num_threads(1)
    t0 = time.time()
    out.mkdir(parents=True, exist_ok=True)
    data = load_data(anatomy, face_model)
    sd = data.pca["sd"].astype(np.float64)
    nv = data.pca["mean"].shape[0]
    s_tr, x_tr, y_tr = data.part(0)
    s_va, x_va, y_va = data.part(1)
    s_te, x_te, y_te = data.part(2)
    print(f"subjects train/val/test {len(y_tr)}/{len(y_va)}/{len(y_te)}, K={data.shape.shape[1]}, V={nv}")
    augmented = None
    if face_fit is not None:
        # What the regressor sees at run time is face_fit's estimate, not the true coefficients: add
        # `fitted_views` synthetic photos per train/val subject, fitted by face_fit.onnx, as extra pairs.
        from .views import fitted_shapes

        with np.load(anatomy / "population.npz", allow_pickle=False) as z:
            faces = z["face_vertices"]
        rng = np.random.default_rng(seed + 1)
        extra = {}
        for split in (0, 1):
            idx = np.flatnonzero(data.split == split)
            rep = np.tile(idx, fitted_views)
            fs = fitted_shapes(face_fit, faces[rep].astype(np.float64), rng)["shape"].astype(np.float64)
            extra[split] = (fs, data.sex[rep], data.coeffs[rep])
        s_tr, x_tr, y_tr = (np.concatenate([a, b]) for a, b in zip((s_tr, x_tr, y_tr), extra[0]))
        s_va, x_va, y_va = (np.concatenate([a, b]) for a, b in zip((s_va, x_va, y_va), extra[1]))
        augmented = {"face_fit": str(face_fit), "views_per_subject": fitted_views,
                     "fitted_shape_rms_error_train": float(np.sqrt(np.mean(
                         (extra[0][0] - np.tile(data.shape[data.split == 0], (fitted_views, 1))) ** 2)))}
        print(f"added {len(extra[0][0])}/{len(extra[1][0])} fitted-shape pairs; {augmented}")
    mu, sigma = s_tr.mean(0), s_tr.std(0) + 1e-6
    f = lambda s, x: baselines.features(s, x, mu, sigma)  # noqa: E731
    # Baselines fit in mm-weighted coefficient space (y*sd) so PLS latent directions follow mm error.
    ridge, ridge_curve = baselines.select_ridge(f(s_tr, x_tr), y_tr * sd, f(s_va, x_va), y_va * sd)
    pls, pls_curve = baselines.select_pls(f(s_tr, x_tr), y_tr * sd, f(s_va, x_va), y_va * sd)
    model, hist = train_regressor(s_tr, x_tr, y_tr, s_va, x_va, y_va, sd, epochs=epochs, seed=seed,
                                  input_noise=input_noise)
    with torch.no_grad():
        mlp_te = model(torch.tensor(s_te, dtype=torch.float32),
                       torch.tensor(x_te.reshape(-1, 1), dtype=torch.float32)).numpy().astype(np.float64)
    preds = {"mean": np.zeros_like(y_te), "ridge": ridge.predict(f(s_te, x_te)) / sd,
             "pls": pls.predict(f(s_te, x_te)) / sd, "mlp": mlp_te}
    report = {
        "subjects": {"train": int(len(y_tr)), "val": int(len(y_va)), "test": int(len(y_te))},
        "num_shape": int(data.shape.shape[1]), "num_vertices": int(nv),
        "ridge_alpha": ridge.hyper, "pls_components": int(pls.hyper), "fitted_shape_augmentation": augmented,
        "mlp": {"best_epoch": hist["best_epoch"], "linear_init": hist["linear_init"],
                "val_rms_init": hist["init_val"] / np.sqrt(nv),
                "val_rms_best": hist["best_val"] / np.sqrt(nv), "epochs": epochs, "seed": seed,
                "input_noise": input_noise},
        "test_vertex_rms_mm": {k: vertex_rms_mm(p, y_te, sd, nv) for k, p in preds.items()},
    }
    print(json.dumps(report["test_vertex_rms_mm"], indent=1))
    save_regressor(model, out / REGRESSOR_CKPT, {"train": report["mlp"]})
    decoder = SkullDecoder.from_pca(data.pca["mean"], data.pca["components"], sd, data.template["parts"], data.hinge,
                                    clearance=clearance_tables(data, face_model))
    save_decoder(out / DECODER_CKPT, decoder, data.template["faces"])
    np.savez(out / "baselines.npz", ridge_coef=ridge.coef, ridge_intercept=ridge.intercept,
             ridge_alpha=ridge.hyper, pls_coef=pls.coef, pls_intercept=pls.intercept, pls_components=pls.hyper,
             shape_mean=mu, shape_std=sigma, target_scale=sd)
    export_regressor(model, out / "skull_regressor.onnx", version)
    export_decoder(decoder_from_arrays(load_decoder_arrays(out / DECODER_CKPT)), out / "skull_decoder.onnx", version)
    # A small committed held-out set lets tests check "beats the mean skull / ridge" on a clean clone.
    n_small = min(HELDOUT_SMALL_N, len(y_te))
    np.savez_compressed(out / HELDOUT_SMALL, shape=s_te[:n_small].astype(np.float32),
                        sex=x_te[:n_small].astype(np.float32), skull_coeffs=y_te[:n_small].astype(np.float32),
                        ridge_coeffs=preds["ridge"][:n_small].astype(np.float32), sd=sd.astype(np.float32))
    if checkpoints is not None:
        checkpoints.mkdir(parents=True, exist_ok=True)
        for name in (REGRESSOR_CKPT, DECODER_CKPT):
            shutil.copyfile(out / name, checkpoints / name)
        tests_data = Path(__file__).resolve().parents[3] / "tests" / "data"
        tests_data.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out / HELDOUT_SMALL, tests_data / HELDOUT_SMALL)
    report["seconds"] = round(time.time() - t0, 1)
    report["curves"] = {"ridge": ridge_curve, "pls": pls_curve}
    (out / "train_report.json").write_text(json.dumps(report, indent=1, default=float))
    return report


def load_baselines(path: Path) -> dict:
    """Ridge and PLS as callables (shape [N,K], sex [N]) -> coefficients [N,50]."""
    z = _load_npz(path, {"ridge_coef", "pls_coef", "shape_mean", "shape_std", "target_scale"})
    out = {}
    for name in ("ridge", "pls"):
        m = baselines.LinearModel(z[f"{name}_coef"], z[f"{name}_intercept"], name, 0.0)
        out[name] = (lambda m_: lambda s, x: m_.predict(baselines.features(s, x, z["shape_mean"], z["shape_std"]))
                     / z["target_scale"])(m)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--anatomy", type=Path, default=Path("build/anatomy"))
    ap.add_argument("--face-model", type=Path, default=None, help="default: ANATOMY/face_model.npz")
    ap.add_argument("--out", type=Path, default=Path("build/skull"))
    ap.add_argument("--checkpoints", type=Path, default=None, help="also copy the safetensors checkpoints here")
    ap.add_argument("--from-checkpoints", type=Path, default=None, help="only re-export ONNX from this directory")
    ap.add_argument("--epochs", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--input-noise", type=float, default=0.0)
    ap.add_argument("--face-fit", type=Path, default=None,
                    help="face_fit.onnx: also train on its fits of synthetic photos of train/val faces")
    ap.add_argument("--fitted-views", type=int, default=2)
    a = ap.parse_args(argv)
    if a.from_checkpoints is not None:
        print(export_from_checkpoints(a.from_checkpoints, a.out))
        return 0
    run(a.anatomy, a.face_model or a.anatomy / "face_model.npz", a.out, a.checkpoints, a.epochs, a.seed,
        a.input_noise, face_fit=a.face_fit, fitted_views=a.fitted_views)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
