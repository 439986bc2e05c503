"""50-component skull PCA with closed-form coefficient projection.

Alignment: every population skull is already in the head frame, which each skull defines by its own
landmarks (porion L/R, left orbitale: a rigid transform, no scaling), so the skulls are rigidly
aligned by construction and size is kept (size is part of what the regressor must predict).

Model: x = mean + sum_k coeff_k * sd_k * component_k, components orthonormal in R^(3V);
coeff_k = (x - mean) . component_k / sd_k, so coefficients of training skulls have unit variance.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .sources import BODYPARTS3D_CREDIT, BODYPARTS3D_LICENSE

NUM_COMPONENTS = 50


@dataclass
class SkullPCA:
    mean: np.ndarray                      # float32 [V,3]
    components: np.ndarray                # float32 [K,V,3], orthonormal when flattened
    sd: np.ndarray                        # float32 [K]
    explained_variance_ratio: np.ndarray  # float32 [K]

    def project(self, skulls: np.ndarray, k: int | None = None) -> np.ndarray:
        """Coefficients [N,k] (units of each component's SD) of skulls [N,V,3]."""
        k = len(self.sd) if k is None else k
        x = np.asarray(skulls, np.float64).reshape(len(skulls), -1) - self.mean.reshape(1, -1)
        return (x @ self.components[:k].reshape(k, -1).T.astype(np.float64)) / self.sd[:k]

    def reconstruct(self, coeffs: np.ndarray) -> np.ndarray:
        coeffs = np.asarray(coeffs, np.float64)
        k = coeffs.shape[1]
        x = self.mean.reshape(1, -1) + (coeffs * self.sd[:k]) @ self.components[:k].reshape(k, -1)
        return x.reshape(len(coeffs), -1, 3)

    def save(self, path: Path) -> None:
        np.savez(path, mean=self.mean.astype(np.float32), components=self.components.astype(np.float32),
                 sd=self.sd.astype(np.float32), explained_variance_ratio=self.explained_variance_ratio.astype(np.float32),
                 alignment=np.asarray("head frame from each skull's porions and left orbitale (rigid, size kept)"),
                 license=np.asarray(BODYPARTS3D_LICENSE), credit=np.asarray(BODYPARTS3D_CREDIT))


def fit_skull_pca(train_skulls: np.ndarray, n_components: int = NUM_COMPONENTS) -> SkullPCA:
    """PCA by SVD of the centred training skulls [N,V,3] (float64 internally)."""
    X = np.asarray(train_skulls, np.float64)
    if X.ndim != 3 or X.shape[2] != 3:
        raise ValueError(f"skulls must be [N,V,3], got {X.shape}")
    n = len(X)
    if n <= n_components:
        raise ValueError(f"need more than {n_components} training skulls, got {n}")
    mean = X.mean(0)
    A = X.reshape(n, -1) - mean.reshape(1, -1)
    # thin SVD through the N x N Gram matrix (N << 3V)
    G = A @ A.T
    w, U = np.linalg.eigh(G)
    order = np.argsort(w)[::-1]
    w, U = np.clip(w[order], 0, None), U[:, order]
    comps = (U[:, :n_components].T @ A) / np.sqrt(w[:n_components])[:, None]
    # re-orthonormalise (Gram-matrix route loses a little precision) and fix signs
    q, r = np.linalg.qr(comps.T)
    comps = (q * np.sign(np.diag(r))).T
    var = w / (n - 1)
    sd = np.sqrt(var[:n_components])
    evr = var[:n_components] / var.sum()
    return SkullPCA(mean.astype(np.float32), comps.reshape(n_components, -1, 3).astype(np.float32),
                    sd.astype(np.float32), evr.astype(np.float32))


def load_skull_pca(path: Path) -> SkullPCA:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: skull PCA not built (python -m cranio_export.anatomy.build)")
    z = np.load(path, allow_pickle=False)
    return SkullPCA(z["mean"], z["components"], z["sd"], z["explained_variance_ratio"])


def reconstruction_table(pca: SkullPCA, skulls: np.ndarray, ks=(5, 10, 20, 30, 40, 50)):
    """Rows (k, cumulative explained variance, mean vertex error mm, 95th percentile vertex error mm)."""
    rows = []
    for k in ks:
        rec = pca.reconstruct(pca.project(skulls, k))
        err = np.linalg.norm(rec - skulls, axis=-1)
        rows.append((k, float(pca.explained_variance_ratio[:k].sum()), float(err.mean()),
                     float(np.percentile(err, 95))))
    return rows
