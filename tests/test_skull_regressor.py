"""Skull regressor and linear baselines on synthetic data with a known answer."""
import numpy as np
import pytest
import torch

from cranio_export.skull import baselines
from cranio_export.skull.regressor import RegressorConfig, SkullRegressor, check_inputs
from cranio_export.skull.train import train_regressor, vertex_rms_mm

torch.set_num_threads(1)


def _synthetic(seed=0, s=700, k=12, c=50, nonlinear=0.6):
    """Linear-Gaussian skull coefficients + a sex-dependent nonlinearity only an MLP can capture."""
    rng = np.random.default_rng(seed)
    shape = rng.normal(size=(s, k))
    sex = (rng.random(s) < 0.5).astype(float)
    a = rng.normal(size=(k + 1, c)) * 0.3
    feat = np.c_[shape, (sex - 0.5) * 2]
    y = feat @ a + nonlinear * np.tanh(shape[:, :3] @ rng.normal(size=(3, c))) * (2 * sex[:, None] - 1)
    y += 0.15 * rng.normal(size=(s, c))
    split = np.r_[np.zeros(int(s * 0.7)), np.ones(int(s * 0.15)), 2 * np.ones(s - int(s * 0.7) - int(s * 0.15))]
    return shape, sex, y, split.astype(int), np.linspace(5, 0.5, c)


def test_ridge_tiny_alpha_is_least_squares():
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(200, 6)), rng.normal(size=(200, 4))
    m = baselines.fit_ridge(x, y, 1e-10)
    x1 = np.c_[x, np.ones(200)]
    ref = np.linalg.lstsq(x1, y, rcond=None)[0]
    np.testing.assert_allclose(m.coef, ref[:-1], atol=1e-8)
    np.testing.assert_allclose(m.intercept, ref[-1], atol=1e-8)


def test_pls_full_rank_equals_least_squares_and_one_component_is_worse():
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(300, 5)), rng.normal(size=(300, 3))
    y += x @ rng.normal(size=(5, 3))
    full = baselines.fit_pls(x, y, 5)
    ols = baselines.fit_ridge(x, y, 0.0)
    np.testing.assert_allclose(full.predict(x), ols.predict(x), atol=1e-7)
    one = baselines.fit_pls(x, y, 1)
    assert np.mean((one.predict(x) - y) ** 2) > np.mean((full.predict(x) - y) ** 2)
    with pytest.raises(ValueError, match="n_components"):
        baselines.fit_pls(x, y, 6)


def test_mlp_beats_linear_baselines_and_mean_on_nonlinear_data():
    shape, sex, y, split, sd = _synthetic()
    tr, va, te = (split == i for i in range(3))
    mu, sig = shape[tr].mean(0), shape[tr].std(0)
    f = lambda m: baselines.features(shape[m], sex[m], mu, sig)  # noqa: E731
    ridge, _ = baselines.select_ridge(f(tr), y[tr] * sd, f(va), y[va] * sd)
    pls, _ = baselines.select_pls(f(tr), y[tr] * sd, f(va), y[va] * sd)
    model, hist = train_regressor(shape[tr], sex[tr], y[tr], shape[va], sex[va], y[va], sd, epochs=40, log=lambda *_: None)
    with torch.no_grad():
        pm = model(torch.tensor(shape[te], dtype=torch.float32), torch.tensor(sex[te, None], dtype=torch.float32)).numpy()
    err = {"mean": vertex_rms_mm(np.zeros_like(y[te]), y[te], sd, 1),
           "ridge": vertex_rms_mm(ridge.predict(f(te)) / sd, y[te], sd, 1),
           "pls": vertex_rms_mm(pls.predict(f(te)) / sd, y[te], sd, 1),
           "mlp": vertex_rms_mm(pm, y[te], sd, 1)}
    assert err["ridge"] < 0.5 * err["mean"]
    assert err["mlp"] < 0.9 * min(err["ridge"], err["pls"]), err
    # Unknown sex (0.5) still gives a sensible answer, between the mean skull and the known-sex one.
    with torch.no_grad():
        pu = model(torch.tensor(shape[te], dtype=torch.float32), torch.full((te.sum(), 1), 0.5)).numpy()
    eu = vertex_rms_mm(pu, y[te], sd, 1)
    assert err["mlp"] < eu < err["mean"]


def test_regressor_starts_at_linear_head_and_checks_inputs():
    cfg = RegressorConfig(num_shape=4, hidden=16, blocks=2)
    m = SkullRegressor(cfg).eval()
    x, s = torch.randn(3, 4), torch.rand(3, 1)
    with torch.no_grad():
        np.testing.assert_allclose(m(x, s).numpy(), m.linear(m.features(x, s)).numpy(), atol=1e-6)
    with pytest.raises(ValueError, match="'shape' must be"):
        check_inputs(np.zeros((3, 5)), np.zeros((3, 1)), 4)
    with pytest.raises(ValueError, match="'sex' must be"):
        check_inputs(np.zeros((3, 4)), np.zeros((2, 1)), 4)
