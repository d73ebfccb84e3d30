"""Reactive skills on the shared basis: incremental = batch, the two
normalisations (positive activations; exact incremental ridge vs eq. (14)'s
refit), multi-style SVD, the learning curve."""

from __future__ import annotations

import numpy as np
import pytest

from reflexd.skills.reactive import ReactiveBasis, fit_reactive, smoothstep
from reflexd.skills.ridge import ridge_solve
from reflexd.skills.zoh import ZohFilter

H = 1.0 / 2000


def bump(sigma: np.ndarray, centre: float, width: float) -> np.ndarray:
    return np.exp(-(((sigma - centre) / width) ** 2))


def synthetic_targets(sigma: np.ndarray) -> np.ndarray:
    """Three styles x 4 channels: left (+y), right (-y), over (+z); stiffness bumps."""
    K = 3
    T = np.zeros((K, sigma.shape[0], 4))
    b = bump(sigma, 0.0, 0.06) - bump(sigma, 0.12, 0.06)  # forcing of a detour and return
    T[0, :, 1] = 40 * b
    T[1, :, 1] = -40 * b
    T[2, :, 2] = 60 * b
    T[:, :, 3] = np.array([1.0, 1.0, 2.0])[:, None] * 100 * b
    return T


@pytest.fixture
def problem():
    sigma = np.arange(-0.3, 0.3, H)
    zoh = ZohFilter(156.25, 25.0, H)
    return sigma, synthetic_targets(sigma), zoh


def test_incremental_weights_equal_a_batch_ridge_fit(problem):
    sigma, targets, zoh = problem
    basis = ReactiveBasis(-0.3, 0.3, 8)
    fit = fit_reactive(sigma, targets, basis, zoh, max_groups=6, tol_m=0.0, min_gain=-1.0,
                       rank=3)
    assert len(basis.groups) == 6
    X = basis.design(sigma)
    G0 = basis.design(sigma, 0)
    lam = 1e-8 * np.trace(G0.T @ G0) / G0.shape[1]
    # batch fit of every class target on the final columns
    for k in range(targets.shape[0]):
        W = ridge_solve(X, targets[k], lam)
        rel = np.linalg.norm(fit.class_weights[k] - W) / np.linalg.norm(W)
        assert rel < 1e-6, (k, rel)


def test_rbf_normalisation_appends_columns_paper_one_changes_them(problem):
    sigma, _, _ = problem
    for normalise, same in (("rbf", True), ("paper", False)):
        b = ReactiveBasis(-0.3, 0.3, 8, normalise=normalise)
        from reflexd.skills.bls import make_group_from_seed

        before = b.design(sigma)
        b.groups.append(make_group_from_seed(0, 8, 10, weight_scale=3.0))
        after = b.design(sigma)
        assert after.shape[1] == before.shape[1] + 10
        assert np.allclose(after[:, :8], before) == same


def test_paper_normaliser_never_vanishes_with_many_groups():
    from reflexd.skills.bls import make_group_from_seed

    b = ReactiveBasis(-0.3, 0.3, 8, normalise="paper")
    for j in range(60):
        b.groups.append(make_group_from_seed(j, 8, 10, weight_scale=50.0, bias_scale=50.0))
    sigma = np.concatenate([np.linspace(-5, 5, 2001), [-1e300, 1e300, 0.0]])
    X = b.design(sigma)
    assert np.all(np.isfinite(X))
    assert X.shape == (sigma.shape[0], 8 + 600)
    # outside the window every column is exactly zero (the gate)
    assert np.all(X[np.abs(sigma) > 0.3] == 0.0)


def test_multi_style_left_and_right_get_opposite_lateral_coefficients(problem):
    sigma, targets, zoh = problem
    fit = fit_reactive(sigma, targets, ReactiveBasis(-0.3, 0.3, 12), zoh, rank=1)
    lam_lat = fit.style_coefficients[1][:, 0]
    assert lam_lat[0] * lam_lat[1] < 0  # left and right: opposite signs
    assert abs(lam_lat[0] + lam_lat[1]) < 1e-9 * abs(lam_lat[0])
    assert abs(lam_lat[2]) < 1e-9  # 'over' has no lateral part
    assert fit.ranks == [1, 1, 1, 1]


def test_rank_by_energy_reconstructs_the_styles(problem):
    sigma, targets, zoh = problem
    fit = fit_reactive(sigma, targets, ReactiveBasis(-0.3, 0.3, 12), zoh, max_groups=10)
    X = fit.basis.design(sigma)
    rec = np.einsum("nj,kjc->knc", X, fit.class_weights)
    assert np.sqrt(np.mean((rec - targets) ** 2)) < 0.05 * np.sqrt(np.mean(targets**2))
    assert fit.ranks[1] == 1  # left/right are one style up to sign


def test_learning_curve_improves_and_stops_at_the_tolerance(problem):
    sigma, targets, zoh = problem
    fit = fit_reactive(sigma, targets, ReactiveBasis(-0.3, 0.3, 5), zoh, tol_m=1e-5,
                       max_groups=15)
    errs = [p.path_rmse_m for p in fit.curve]
    assert errs[-1] < 0.5 * errs[0]
    assert fit.curve[0].groups == 0 and fit.curve[-1].groups == len(fit.basis.groups)
    # it stopped for a reason: tolerance, no more gain, or the cap
    last = fit.curve[-1]
    assert last.path_rmse_m <= 1e-5 or len(fit.basis.groups) in (15,) or \
        last.path_rmse_m > 0.98 * fit.curve[-4].path_rmse_m


def test_bad_targets_are_refused(problem):
    sigma, targets, zoh = problem
    t = targets.copy()
    t[0, 10, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fit_reactive(sigma, t, ReactiveBasis(-0.3, 0.3, 5), zoh)
    with pytest.raises(ValueError, match="shape"):
        fit_reactive(sigma[:-1], targets, ReactiveBasis(-0.3, 0.3, 5), zoh)
    with pytest.raises(ValueError, match="normalise"):
        ReactiveBasis(-0.3, 0.3, 5, normalise="tanh")
    with pytest.raises(ValueError, match="sigma_lo"):
        ReactiveBasis(0.3, -0.3, 5)


def test_basis_round_trips_through_a_dict(problem):
    sigma, targets, zoh = problem
    fit = fit_reactive(sigma, targets, ReactiveBasis(-0.3, 0.3, 6), zoh, max_groups=3,
                       tol_m=0.0, min_gain=-1.0)
    b2 = ReactiveBasis.from_dict(fit.basis.to_dict())
    np.testing.assert_array_equal(b2.design(sigma), fit.basis.design(sigma))


def test_smoothstep_is_c2_and_clipped():
    v = np.linspace(-1, 2, 3001)
    s = smoothstep(v)
    assert s[0] == 0.0 and s[-1] == 1.0
    d2 = np.diff(s, 2)
    assert np.abs(d2).max() < 1e-5


def test_eq23_damping_sign_reproduces_the_deviation():
    """The target of eq. (23) with +D drives the DMP along the demonstrated
    deviation; the printed -D does not."""
    from reflexd.skills.reactive import forcing_of_deviation

    K, D = 156.25, 25.0
    zoh = ZohFilter(K, D, H)
    t = np.arange(0.0, 0.6, H)
    dev = 0.03 * smoothstep((t - 0.05) / 0.15) * smoothstep((0.55 - t) / 0.15)
    F = forcing_of_deviation(dev[:, None], H, K, D, 31)
    mid = lambda f: 0.5 * (f[:-1] + f[1:])  # noqa: E731 - held over each step, as the rollout does
    x, _ = zoh.run(mid(F), np.zeros(1), np.zeros(1))
    assert np.abs(x[:, 0] - dev[:-1]).max() < 1e-4  # 0.1 mm on a 30 mm detour
    F_paper = F - 2 * D * np.gradient(dev, H)[:, None]  # the same target with -D
    x_paper, _ = zoh.run(mid(F_paper), np.zeros(1), np.zeros(1))
    assert np.abs(x_paper[:, 0] - dev[:-1]).max() > 3e-3
