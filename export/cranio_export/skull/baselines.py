"""Linear baselines for the skull regressor, closed form in numpy (no scikit-learn needed).

Both take the same features as the residual MLP (standardised face shape coefficients and the sex
covariate mapped to -1/0/+1) and predict the 50 skull PCA coefficients.

* Ridge: ``B = (XᵀX + αI)⁻¹ XᵀY`` on centred data, α chosen on the validation split.
* PLS2 (NIPALS with deflation, as in Wold/sklearn's PLSRegression without Y scaling): the number
  of latent components is chosen on the validation split.

The "mean skull" baseline is the zero coefficient vector; the "template skull" is the template mesh
itself (see evaluate.py), neither needs fitting.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def features(shape: np.ndarray, sex: np.ndarray, shape_mean: np.ndarray, shape_std: np.ndarray) -> np.ndarray:
    """The regressor's input features (kept identical to SkullRegressor.features)."""
    shape = np.asarray(shape, np.float64)
    sex = np.asarray(sex, np.float64).reshape(-1, 1)
    if shape.ndim != 2 or shape.shape[0] != sex.shape[0]:
        raise ValueError(f"features: shape [N,K] and sex [N,1] must agree, got {shape.shape} and {sex.shape}")
    return np.concatenate([(shape - shape_mean) / shape_std, (sex - 0.5) * 2.0], axis=1)


@dataclass
class LinearModel:
    """y = x @ coef + intercept, on the feature space above."""

    coef: np.ndarray  # [D, 50]
    intercept: np.ndarray  # [50]
    name: str
    hyper: float  # alpha for ridge, number of components for PLS

    def predict(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)
        if x.ndim != 2 or x.shape[1] != self.coef.shape[0]:
            raise ValueError(f"{self.name}: expected features [N,{self.coef.shape[0]}], got {x.shape}")
        return x @ self.coef + self.intercept


def _mse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean((a - b) ** 2))


def fit_ridge(x: np.ndarray, y: np.ndarray, alpha: float) -> LinearModel:
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    xm, ym = x.mean(0), y.mean(0)
    xc, yc = x - xm, y - ym
    gram = xc.T @ xc + alpha * np.eye(x.shape[1])
    coef = np.linalg.solve(gram, xc.T @ yc)
    return LinearModel(coef=coef, intercept=ym - xm @ coef, name="ridge", hyper=float(alpha))


def fit_pls(x: np.ndarray, y: np.ndarray, n_components: int, max_iter: int = 500, tol: float = 1e-10) -> LinearModel:
    """PLS2 by NIPALS with X and Y deflation; returns the equivalent linear map."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    n, d = x.shape
    if not 1 <= n_components <= min(n - 1, d):
        raise ValueError(f"pls: n_components must be in [1, {min(n - 1, d)}], got {n_components}")
    xm, ym = x.mean(0), y.mean(0)
    xk, yk = x - xm, y - ym
    w_all, p_all, q_all = [], [], []
    for _ in range(n_components):
        # Start from the Y column with the largest variance, iterate to the dominant pair.
        u = yk[:, np.argmax((yk ** 2).sum(0))].copy()
        w = np.zeros(d)
        for _ in range(max_iter):
            w_new = xk.T @ u
            w_new /= np.linalg.norm(w_new) + 1e-300
            t = xk @ w_new
            c = yk.T @ t / (t @ t)
            u = yk @ c / (c @ c)
            if np.linalg.norm(w_new - w) < tol:
                w = w_new
                break
            w = w_new
        t = xk @ w
        tt = t @ t
        p = xk.T @ t / tt
        q = yk.T @ t / tt
        xk = xk - np.outer(t, p)
        yk = yk - np.outer(t, q)
        w_all.append(w)
        p_all.append(p)
        q_all.append(q)
    w_m, p_m, q_m = np.stack(w_all, 1), np.stack(p_all, 1), np.stack(q_all, 1)
    coef = w_m @ np.linalg.solve(p_m.T @ w_m, q_m.T)
    return LinearModel(coef=coef, intercept=ym - xm @ coef, name="pls", hyper=float(n_components))


def select_ridge(x_tr, y_tr, x_va, y_va, alphas=None) -> tuple[LinearModel, dict]:
    """Best ridge on the validation split; returns the model and the validation curve."""
    if alphas is None:
        alphas = np.logspace(-3, 4, 29)
    curve = {}
    best = None
    for a in alphas:
        m = fit_ridge(x_tr, y_tr, float(a))
        err = _mse(m.predict(x_va), y_va)
        curve[float(a)] = err
        if best is None or err < best[0]:
            best = (err, m)
    return best[1], curve


def select_pls(x_tr, y_tr, x_va, y_va, max_components: int | None = None) -> tuple[LinearModel, dict]:
    d = np.asarray(x_tr).shape[1]
    top = min(d, np.asarray(x_tr).shape[0] - 1, max_components or d)
    curve = {}
    best = None
    for k in range(1, top + 1):
        m = fit_pls(x_tr, y_tr, k)
        err = _mse(m.predict(x_va), y_va)
        curve[k] = err
        if best is None or err < best[0]:
            best = (err, m)
    return best[1], curve
