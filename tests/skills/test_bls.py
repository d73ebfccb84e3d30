"""Tests of reflexd.skills.bls (enhancement groups, eq. 13), .ridge (ridge solvers), .greville (9)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reflexd.skills.bls import ACTIVATIONS, EnhancementGroup, activate, make_group, make_group_from_seed
from reflexd.skills.greville import greville_add
from reflexd.skills.ridge import IncrementalRidge, NearlyDependentColumnsError, ridge_solve


def rel_err(x: np.ndarray, ref: np.ndarray) -> float:
    return float(np.linalg.norm(x - ref) / np.linalg.norm(ref))


def rbf_basis(N: int = 1000, n: int = 50) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw Gaussians Phi (N, n), normalised Psi = Phi s / sum(Phi), and s.

    Centres evenly spaced over s in [0, 1]; width sigma = 2 x spacing
    (h = 1 / (2 sigma^2)). cond(Psi) is ~2.9e8 for N = 1000, n = 50.
    """
    s = np.linspace(0.0, 1.0, N)
    centres = np.linspace(0.0, 1.0, n)
    sigma = 2.0 * (centres[1] - centres[0])
    Phi = np.exp(-((s[:, None] - centres[None, :]) ** 2) / (2.0 * sigma**2))
    Psi = Phi * s[:, None] / Phi.sum(axis=1, keepdims=True)
    return Phi, Psi, s


def rbf_targets(s: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return np.column_stack(
        [
            np.sin(2 * np.pi * s) * s,
            np.exp(-30.0 * (s - 0.6) ** 2),
            s**2 + 0.01 * rng.normal(size=s.size),
        ]
    )


def rbf_blocks(Phi: np.ndarray, s: np.ndarray, groups: list[EnhancementGroup]) -> list[np.ndarray]:
    # normalise="rbf": enhancement columns eta * s / sum(phi), appended to Psi.
    norm = Phi.sum(axis=1, keepdims=True)
    return [g.features(Phi) * s[:, None] / norm for g in groups]


# ---------------------------------------------------------------- incremental == batch


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    c0=st.integers(1, 30),
    group_sizes=st.lists(st.integers(1, 12), min_size=1, max_size=10),
    k=st.integers(1, 4),
    extra_rows=st.integers(5, 80),
    ridge=st.sampled_from([1e-6, 1e-3, 1e-1, 1.0, 10.0]),
)
def test_incremental_equals_batch_well_posed(
    seed: int, c0: int, group_sizes: list[int], k: int, extra_rows: int, ridge: float
) -> None:
    rng = np.random.default_rng(seed)
    N = c0 + sum(group_sizes) + extra_rows
    A0 = rng.normal(size=(N, c0))
    Y = rng.normal(size=(N, k))
    inc = IncrementalRidge(A0, Y, ridge)
    assert rel_err(inc.weights, ridge_solve(A0, Y, ridge)) <= 1e-8
    cols = [A0]
    for p in group_sizes:
        B = rng.normal(size=(N, p)) * rng.uniform(0.1, 10.0)
        inc.add_columns(B)
        cols.append(B)
        A = np.hstack(cols)
        W_batch = ridge_solve(A, Y, ridge)
        assert inc.weights.shape == (A.shape[1], k)
        assert inc.n_columns == A.shape[1]
        assert rel_err(inc.weights, W_batch) <= 1e-8
    np.testing.assert_array_equal(inc.design_matrix, A)
    assert inc.block_sizes == (c0, *group_sizes)


def test_ridge_solve_matches_normal_equations() -> None:
    rng = np.random.default_rng(1)
    A = rng.normal(size=(40, 7))
    Y = rng.normal(size=(40, 2))
    W = ridge_solve(A, Y, 0.5)
    np.testing.assert_allclose((A.T @ A + 0.5 * np.eye(7)) @ W, A.T @ Y, rtol=1e-12, atol=1e-12)


def test_residual_rms_is_that_of_the_batch_fit() -> None:
    rng = np.random.default_rng(2)
    A0 = rng.normal(size=(60, 5))
    B = rng.normal(size=(60, 4))
    Y = rng.normal(size=(60, 3))
    inc = IncrementalRidge(A0, Y, 1e-2)
    inc.add_columns(B)
    A = np.hstack([A0, B])
    r = A @ ridge_solve(A, Y, 1e-2) - Y
    assert inc.residual_rms == pytest.approx(float(np.sqrt(np.mean(r**2))), rel=1e-10)
    np.testing.assert_allclose(
        inc.residual_rms_per_output, np.sqrt(np.mean(r**2, axis=0)), rtol=1e-10
    )
    # The fit improves (weakly) with more columns: ridge objective is nested.
    inc0 = IncrementalRidge(A0, Y, 1e-2)
    assert inc.residual_rms < inc0.residual_rms


def test_condition_estimate_order_of_magnitude() -> None:
    rng = np.random.default_rng(3)
    A = rng.normal(size=(80, 20)) @ np.diag(np.logspace(0, -3, 20))
    inc = IncrementalRidge(A[:, :10], rng.normal(size=(80, 1)), 1e-4)
    inc.add_columns(A[:, 10:])
    G = A.T @ A + 1e-4 * np.eye(20)
    ratio = inc.condition_estimate / np.linalg.cond(G, 1)
    assert 0.1 <= ratio <= 1e3


# ---------------------------------------------------------------- ill-posed normalised-RBF basis


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_incremental_equals_batch_ill_posed_rbf(seed: int) -> None:
    Phi, Psi, s = rbf_basis()
    assert np.linalg.cond(Psi) > 1e7  # the data really is ill-posed
    rng = np.random.default_rng(seed)
    Y = rbf_targets(s, rng)
    n_groups = 5 + seed * 2 + 1  # 6, 8, 10 groups of 10
    blocks = rbf_blocks(Phi, s, [make_group(rng, 50, 10) for _ in range(n_groups)])
    ridge = 1e-6
    inc = IncrementalRidge(Psi, Y, ridge)
    cols = [Psi]
    for B in blocks:
        inc.add_columns(B)
        cols.append(B)
        assert rel_err(inc.weights, ridge_solve(np.hstack(cols), Y, ridge)) <= 1e-6


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_greville_drifts_while_regularised_incremental_does_not(seed: int) -> None:
    """On the ill-conditioned normalised-RBF basis the unregularised update (9) drifts.

    Over ten sigmoid groups the Greville weights move far from the batch
    minimum-norm least-squares weights (lstsq) and grow huge, and its fit
    becomes worse than the batch fit on the same columns; the regularised
    incremental solver stays at rounding distance from its batch counterpart.
    """
    Phi, Psi, s = rbf_basis()
    rng = np.random.default_rng(seed)
    Y = rbf_targets(s, rng)
    blocks = rbf_blocks(Phi, s, [make_group(rng, 50, 10) for _ in range(10)])
    ridge = 1e-6

    inc = IncrementalRidge(Psi, Y, ridge)
    A, P, W = Psi, np.linalg.pinv(Psi), np.linalg.pinv(Psi) @ Y
    inc_drift, grev_drift = [], []
    for B in blocks:
        inc.add_columns(B)
        A, P, W = greville_add(A, P, W, B, Y)
        inc_drift.append(rel_err(inc.weights, ridge_solve(A, Y, ridge)))
        W_lstsq = np.linalg.lstsq(A, Y, rcond=None)[0]
        grev_drift.append(rel_err(W, W_lstsq))

    assert max(inc_drift) <= 1e-6
    assert max(grev_drift) >= 1e3 * max(inc_drift)
    assert grev_drift[-1] >= 0.1  # >= 10 % off the batch solution after ten additions
    assert np.abs(W).max() >= 1e4 * np.abs(inc.weights).max()  # near-degenerate blow-up
    rms_grev = float(np.sqrt(np.mean((A @ W - Y) ** 2)))
    rms_lstsq = float(np.sqrt(np.mean((A @ W_lstsq - Y) ** 2)))
    assert rms_grev > 1.1 * rms_lstsq  # the drift is not harmless: the fit degrades
    assert inc.residual_rms <= 1.1 * rms_lstsq


# ---------------------------------------------------------------- many groups, positive activations


def test_many_groups_stay_finite() -> None:
    Phi, Psi, s = rbf_basis()
    rng = np.random.default_rng(7)
    Y = rbf_targets(s, rng)[:, :2]
    groups = [make_group(rng, 50, 10) for _ in range(50)]
    etas = [g.features(Phi) for g in groups]
    for eta in etas:
        assert np.isfinite(eta).all() and (eta > 0).all() and (eta < 1).all()

    # Paper normalisation (eq. 14): denominator sum(phi) + sum(eta) stays positive.
    eta_all = np.hstack(etas)
    denom = Phi.sum(axis=1) + eta_all.sum(axis=1)
    assert (denom > 0).all()
    lam = np.hstack([Phi, eta_all]) * (s / denom)[:, None]
    assert np.isfinite(lam).all()
    np.testing.assert_allclose(lam.sum(axis=1), s, rtol=1e-12, atol=1e-15)

    # rbf normalisation, incremental over all 50 groups.
    inc = IncrementalRidge(Psi, Y, 1e-6)
    for B in rbf_blocks(Phi, s, groups):
        inc.add_columns(B)
    assert inc.n_columns == 50 + 500
    assert np.isfinite(inc.weights).all()
    assert np.isfinite(inc.residual_rms)


@pytest.mark.parametrize("activation", ACTIVATIONS)
def test_activation_stays_in_range_for_huge_inputs(activation: str) -> None:
    rng = np.random.default_rng(8)
    g = make_group(rng, 50, 10, activation=activation)
    Phi = rng.choice([-1e4, 1e4], size=(200, 50)) * rng.uniform(0.5, 1.0, size=(200, 50))
    with np.errstate(all="raise"):  # no overflow / underflow warnings either
        eta = g.features(Phi)
    assert np.isfinite(eta).all()
    assert (eta > 0).all()
    if activation == "sigmoid":
        assert (eta < 1).all()
    z = np.array([-1e308, -1e4, -800.0, -40.0, 0.0, 40.0, 800.0, 1e4, 1e308])
    with np.errstate(all="raise"):
        v = activate(z, activation)
    assert np.isfinite(v).all() and (v > 0).all()
    if activation == "sigmoid":
        assert (v < 1).all()
        assert np.all(np.diff(v) >= 0)


def test_activation_values_match_formula_in_normal_range() -> None:
    z = np.linspace(-30, 30, 601)
    np.testing.assert_allclose(activate(z, "sigmoid"), 1 / (1 + np.exp(-z)), rtol=1e-14)
    np.testing.assert_allclose(activate(z, "softplus"), np.log1p(np.exp(z)), rtol=1e-13)
    rng = np.random.default_rng(9)
    g = make_group(rng, 4, 3)
    Phi = rng.uniform(size=(5, 4))
    np.testing.assert_allclose(g.features(Phi), 1 / (1 + np.exp(-(Phi @ g.W + g.beta))), rtol=1e-14)
    np.testing.assert_array_equal(g.features(Phi[2]), g.features(Phi)[2])


# ---------------------------------------------------------------- Greville (9) == pinv


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    c=st.integers(1, 6),
    p=st.integers(1, 4),
    k=st.integers(1, 3),
    one_d=st.booleans(),
)
def test_greville_equals_pinv_well_conditioned(
    seed: int, c: int, p: int, k: int, one_d: bool
) -> None:
    rng = np.random.default_rng(seed)
    N = 3 * (c + p) + 5
    A = rng.normal(size=(N, c))
    a = rng.normal(size=(N, 1 if one_d else p))
    Y = rng.normal(size=(N, k))
    P = np.linalg.pinv(A)
    A_new, P_new, W_new = greville_add(A, P, P @ Y, a[:, 0] if one_d else a, Y)
    M = np.hstack([A, a])
    np.testing.assert_array_equal(A_new, M)
    np.testing.assert_allclose(P_new, np.linalg.pinv(M), rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(W_new, np.linalg.pinv(M) @ Y, rtol=1e-9, atol=1e-11)


def test_greville_c_zero_branch_uses_a_relative_threshold() -> None:
    rng = np.random.default_rng(10)
    A = rng.normal(size=(30, 4))
    Y = rng.normal(size=(30, 2))
    P = np.linalg.pinv(A)
    # A new column in the span of A, plus rounding-sized noise: an exact c == 0
    # test would take the c^+ branch and divide by ~1e-15.
    a = A @ rng.normal(size=4) + 1e-15 * rng.normal(size=30)
    _, P_new, W_new = greville_add(A, P, P @ Y, a, Y)
    M = np.hstack([A, a[:, None]])
    ref = np.linalg.pinv(M, 1e-10)  # rank 4: cut the rounding-sized singular value
    np.testing.assert_allclose(P_new, ref, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(W_new, ref @ Y, rtol=1e-6, atol=1e-9)
    assert np.abs(W_new).max() < 1e3
    # With tol = 0 the same data takes the c^+ branch and blows up (why a threshold).
    _, _, W_bad = greville_add(A, P, P @ Y, a, Y, tol=0.0)
    assert np.abs(W_bad).max() > 1e6


def test_greville_zero_column() -> None:
    rng = np.random.default_rng(11)
    A = rng.normal(size=(12, 3))
    Y = rng.normal(size=(12, 1))
    P = np.linalg.pinv(A)
    _, P_new, W_new = greville_add(A, P, P @ Y, np.zeros(12), Y)
    np.testing.assert_allclose(P_new, np.vstack([P, np.zeros((1, 12))]), atol=1e-14)
    np.testing.assert_allclose(W_new, np.vstack([P @ Y, [[0.0]]]), atol=1e-14)


# ---------------------------------------------------------------- numerical dependence


def test_dependent_columns_at_tiny_ridge_raise_and_leave_state_unchanged() -> None:
    rng = np.random.default_rng(12)
    A0 = rng.normal(size=(50, 6))
    Y = rng.normal(size=(50, 2))
    inc = IncrementalRidge(A0, Y, 1e-14)
    W_before = inc.weights
    dup = A0[:, :3] @ np.array([[1.0, 2.0], [0.5, -1.0], [0.0, 1.0]])  # in span(A0)
    with pytest.raises(NearlyDependentColumnsError, match="ridge"):
        inc.add_columns(dup)
    with pytest.raises(np.linalg.LinAlgError):
        inc.add_columns(dup)
    with pytest.raises(ValueError):
        inc.add_columns(dup)
    assert inc.n_columns == 6 and inc.block_sizes == (6,)
    np.testing.assert_array_equal(inc.weights, W_before)
    # Still usable: an independent block is accepted and matches batch.
    B = rng.normal(size=(50, 3))
    inc.add_columns(B)
    assert rel_err(inc.weights, ridge_solve(np.hstack([A0, B]), Y, 1e-14)) <= 1e-8
    # A ridge well above the rounding floor accepts the same dependent block.
    inc2 = IncrementalRidge(A0, Y, 1e-3)
    inc2.add_columns(dup)
    assert rel_err(inc2.weights, ridge_solve(np.hstack([A0, dup]), Y, 1e-3)) <= 1e-8
    with pytest.raises(NearlyDependentColumnsError):
        ridge_solve(np.hstack([A0, dup]), Y, 1e-14)


def test_small_pivot_ratio_is_rejected_even_when_cholesky_succeeds() -> None:
    rng = np.random.default_rng(15)
    A0 = rng.normal(size=(50, 6))
    Y = rng.normal(size=(50, 2))
    # Nearly in span(A0): the new direction has ~1e-12 of the column's squared
    # norm -- positive definite in floating point, but only ~4 digits survive.
    near = A0 @ rng.normal(size=(6, 2)) + 1e-6 * rng.normal(size=(50, 2))
    inc = IncrementalRidge(A0, Y, 1e-14)
    with pytest.raises(NearlyDependentColumnsError, match="pivot ratio"):
        inc.add_columns(near)
    assert inc.n_columns == 6
    with pytest.raises(NearlyDependentColumnsError, match="pivot ratio"):
        ridge_solve(np.hstack([A0, near]), Y, 1e-14)
    # pivot_tol = 0 accepts it (Cholesky itself succeeds) and still agrees with
    # batch, at the reduced accuracy the pivot ratio predicts.
    loose = IncrementalRidge(A0, Y, 1e-14, pivot_tol=0.0)
    loose.add_columns(near)
    W_batch = ridge_solve(np.hstack([A0, near]), Y, 1e-14, pivot_tol=0.0)
    assert rel_err(loose.weights, W_batch) <= 1e-2


# ---------------------------------------------------------------- bad inputs


def test_bad_inputs_raise_value_error_naming_the_argument() -> None:
    rng = np.random.default_rng(13)
    A = rng.normal(size=(20, 3))
    Y = rng.normal(size=(20, 2))
    nanA = A.copy()
    nanA[3, 1] = np.nan
    nanY = Y.copy()
    nanY[0, 0] = np.inf

    with pytest.raises(ValueError, match=r"\bA\b.*NaN"):
        ridge_solve(nanA, Y, 1.0)
    with pytest.raises(ValueError, match=r"\bY\b.*NaN"):
        ridge_solve(A, nanY, 1.0)
    with pytest.raises(ValueError, match=r"\bY\b.*rows"):
        ridge_solve(A, Y[:-1], 1.0)
    with pytest.raises(ValueError, match=r"\bA0\b.*NaN"):
        IncrementalRidge(nanA, Y, 1.0)
    with pytest.raises(ValueError, match=r"\bY\b.*rows"):
        IncrementalRidge(A, Y[:-2], 1.0)
    for bad_ridge in (0.0, -1.0, float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match=r"\bridge\b"):
            ridge_solve(A, Y, bad_ridge)
        with pytest.raises(ValueError, match=r"\bridge\b"):
            IncrementalRidge(A, Y, bad_ridge)
    with pytest.raises(ValueError, match=r"\bY\b.*2-D"):
        ridge_solve(A, Y[:, 0], 1.0)

    inc = IncrementalRidge(A, Y, 1.0)
    B = rng.normal(size=(20, 2))
    B[5, 0] = np.nan
    with pytest.raises(ValueError, match=r"\bB\b.*NaN"):
        inc.add_columns(B)
    with pytest.raises(ValueError, match=r"\bB\b.*rows"):
        inc.add_columns(rng.normal(size=(19, 2)))
    assert inc.n_columns == 3

    for bad in ("tanh", "relu", "Sigmoid", None):
        with pytest.raises(ValueError, match="activation"):
            make_group(rng, 5, 3, activation=bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="activation"):
            EnhancementGroup(W=np.ones((5, 3)), beta=np.zeros(3), activation=bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="activation"):
            activate(np.zeros(3), bad)  # type: ignore[arg-type]

    g = make_group(rng, 5, 3)
    with pytest.raises(ValueError, match=r"\bPhi\b.*NaN"):
        g.features(np.full((4, 5), np.nan))
    with pytest.raises(ValueError, match=r"\bPhi\b.*shape"):
        g.features(np.ones((4, 6)))
    with pytest.raises(ValueError, match=r"\bbeta\b"):
        EnhancementGroup(W=np.ones((5, 3)), beta=np.zeros(2))
    with pytest.raises(ValueError, match=r"\bW\b.*NaN"):
        EnhancementGroup(W=np.full((5, 3), np.nan), beta=np.zeros(3))
    with pytest.raises(ValueError, match=r"\bp\b"):
        make_group(rng, 5, 0)
    with pytest.raises(ValueError, match=r"weight_scale"):
        make_group(rng, 5, 3, weight_scale=0.0)
    with pytest.raises(TypeError, match=r"\brng\b"):
        make_group(np.random.RandomState(0), 5, 3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\bseed\b"):
        make_group_from_seed(-1, 5, 3)

    P = np.linalg.pinv(A)
    with pytest.raises(ValueError, match=r"\bA_pinv\b"):
        greville_add(A, P.T, P @ Y, np.ones(20), Y)
    with pytest.raises(ValueError, match=r"\ba\b.*rows"):
        greville_add(A, P, P @ Y, np.ones(19), Y)
    with pytest.raises(ValueError, match=r"\ba\b.*NaN"):
        greville_add(A, P, P @ Y, np.full(20, np.nan), Y)
    with pytest.raises(ValueError, match=r"\btol\b"):
        greville_add(A, P, P @ Y, np.ones(20), Y, tol=-1.0)


# ---------------------------------------------------------------- serialisation, seeds


def test_group_dict_round_trip_is_exact() -> None:
    rng = np.random.default_rng(14)
    for activation in ACTIVATIONS:
        g = make_group(rng, 50, 10, weight_scale=3.7, bias_scale=0.3, activation=activation)
        d = g.to_dict()
        assert isinstance(d["W"], list) and isinstance(d["W"][0], list)
        g2 = EnhancementGroup.from_dict(d)
        g3 = EnhancementGroup.from_dict(json.loads(json.dumps(d)))
        for h in (g2, g3):
            assert h == g
            np.testing.assert_array_equal(h.W, g.W)
            np.testing.assert_array_equal(h.beta, g.beta)
            assert h.activation == activation
    gs = make_group_from_seed(5, 50, 10, 2.0, 0.5, "softplus")
    assert EnhancementGroup.from_dict(json.loads(json.dumps(gs.to_dict()))) == gs
    assert gs != make_group_from_seed(5, 50, 10, 2.0, 0.5, "sigmoid")


def test_make_group_from_seed_is_deterministic() -> None:
    g1 = make_group_from_seed(123, 50, 10, 1.5, 0.7)
    g2 = make_group_from_seed(123, 50, 10, 1.5, 0.7)
    g3 = make_group_from_seed(124, 50, 10, 1.5, 0.7)
    assert g1 == g2
    np.testing.assert_array_equal(g1.W, g2.W)
    assert not np.array_equal(g1.W, g3.W)
    # Same stream as make_group with default_rng(seed).
    g4 = make_group(np.random.default_rng(123), 50, 10, 1.5, 0.7)
    np.testing.assert_array_equal(g1.W, g4.W)
    np.testing.assert_array_equal(g1.beta, g4.beta)
    # Seed-only form: the skill file stores the seed, the group is redrawn.
    d = g1.to_dict(arrays=False)
    assert "W" not in d and "beta" not in d
    assert EnhancementGroup.from_dict(json.loads(json.dumps(d))) == g1
    with pytest.raises(ValueError, match="make_group_from_seed"):
        g4.to_dict(arrays=False)
    # Arrays are frozen with the group.
    with pytest.raises(ValueError):
        g1.W[0, 0] = 1.0
    assert g1.W.shape == (50, 10) and g1.beta.shape == (10,)
    assert np.all(np.abs(g1.beta) <= 0.7)
