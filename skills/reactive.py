"""Reactive skills: forcing terms added to the ordinary DMP, learned with
broad-learning enhancement groups, several styles at once — paper eqs. (12)-(28).

**Where the reaction lives (the blending trap).** A reaction is a forcing term
Delta f added to the ordinary DMP's transformation system. Because that system
is linear and time-invariant, a forcing shifted in time produces the same path
deviation shifted in time. Reactions are therefore learned on a phase measured
from the obstacle: sigma = (t - t_obs) / tau, where t_obs is the time at which
the *ordinary* reference reaches the obstacle's along-path coordinate. All
reactive skills share one basis over sigma, so blending their weights (the
fuzzy step) yields one reaction centred on the new obstacle, not two
half-reactions at the two demonstrated places.

**Basis over sigma.** n Gaussian kernels phi_i(sigma) evenly spaced over the
learned window [sigma_lo, sigma_hi], widths from the spacing, and a C2 gate
g(sigma) (quintic smoothstep over ``gate_frac`` of the window at each end)
that plays the role of the canonical s of eq. (4): it makes every column exactly
zero outside the window, so a reaction starts and ends with zero forcing.
Enhancement group j (eq. 13): eta_j = zeta(Phi(sigma) W_j + beta_j), with zeta
strictly positive (sigmoid, so eq. (14)'s normaliser cannot vanish) and W_j,
beta_j from a stored seed.

**Two normalisations, one interface.**

* ``"rbf"`` (default): columns [phi g / sum phi | eta_j g / sum phi]. Adding a
  group appends columns and leaves earlier ones unchanged, so the regularised
  normal equations are extended by a block-Cholesky update
  (:class:`reflexd.skills.ridge.IncrementalRidge`) and the incremental weights
  equal a batch ridge fit on the same columns. Both the RBF weights and the new
  enhancement weights are updated at every addition.
* ``"paper"``: eq. (14) literally, columns [phi, eta] g / (sum phi + sum eta).
  The normaliser changes with every group, so each addition rebuilds the matrix
  and refits (batch ridge).

**Target (eq. 23).** Delta f^Tar = A f^N_Tar - A f(s): the demonstrated
reaction's forcing target (eq. 22) minus the ordinary skill's forcing, on the
reaction's own normalised time (same tau), expressed in absolute units (task
frame metres; the reaction does not scale with path length). Note that eq. (23)
as printed has -D (v^N - v); eq. (3) solved for the forcing gives +D (v^N - v).

**Styles (eqs. 25-28).** For each output channel a the class-mean targets are
stacked as columns, Delta F_a = U S V^T, truncated to rank r_a (by default the
smallest rank keeping ``energy`` of the squared singular values; ``rank=1``
reproduces the paper). The base targets U_r S_r are fitted on the shared basis;
the style coefficients lambda_k = V_r[k] give each class's weights as
theta_k = theta_base lambda_k.

**Learning curve (Fig. 8).** Groups are added until the reaction's path RMSE
(the deviation the forcing error causes, through the DMP's own dynamics) falls
below ``tol_m``, stops improving (less than ``min_gain`` over three groups) or
``max_groups`` is reached; the error at every group count is kept.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from reflexd.skills.bls import EnhancementGroup, make_group_from_seed
from reflexd.skills.ridge import IncrementalRidge, ridge_solve
from reflexd.skills.smoothing import smooth_derivatives
from reflexd.skills.zoh import ZohFilter

__all__ = [
    "ReactiveBasis",
    "LearningCurvePoint",
    "ReactiveFit",
    "fit_reactive",
    "smoothstep",
    "forcing_of_deviation",
]

_NORMALISE = ("rbf", "paper")


def smoothstep(v: np.ndarray) -> np.ndarray:
    """Quintic C2 smoothstep on [0, 1] (0 below, 1 above)."""
    v = np.clip(v, 0.0, 1.0)
    return v * v * v * (v * (6.0 * v - 15.0) + 10.0)


def forcing_of_deviation(dev: np.ndarray, h: float, K: float, D: float, window: int) -> np.ndarray:
    """Eq. (23): the reactive forcing that makes the DMP deviate by ``dev``.

    With Delta = x^N - x on a normalised-time grid of step ``h``,
    Delta f = Delta'' + D Delta' + K Delta (Savitzky-Golay derivatives over
    ``window`` samples). This is eq. (3) solved for the forcing of the
    deviation, +D (v^N - v); the paper's eq. (23) prints -D (its eqs. (21) and
    (22) print -D v where eq. (3) gives +D v), which would not reproduce the
    demonstration.

    Args:
        dev: (N, c) deviations; h: grid step (normalised time); K, D: the DMP's
            spring and damping; window: odd number of samples.
    Returns (N, c).
    """
    y, yd, ydd = smooth_derivatives(dev, h, window)
    return ydd + D * yd + K * y


@dataclass
class ReactiveBasis:
    """Shared basis of all reactive skills over the obstacle-relative phase sigma.

    Attributes:
        sigma_lo, sigma_hi: learned window, in units of tau (dimensionless).
        n_kernels: Gaussian kernels over the window.
        normalise: "rbf" or "paper" (module docstring).
        gate_frac: fraction of the window over which the gate rises / falls.
        node_scale: standard deviation of the enhancement weights W.
        groups: enhancement groups in the order they were added.
    """

    sigma_lo: float
    sigma_hi: float
    n_kernels: int = 12
    normalise: str = "rbf"
    gate_frac: float = 0.12
    overlap: float = 0.5
    node_scale: float = 3.0
    groups: list[EnhancementGroup] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.normalise not in _NORMALISE:
            raise ValueError(f"normalise must be one of {_NORMALISE}, got {self.normalise!r}")
        if not (np.isfinite(self.sigma_lo) and np.isfinite(self.sigma_hi)
                and self.sigma_hi > self.sigma_lo):
            raise ValueError(f"need sigma_lo < sigma_hi, got {self.sigma_lo}, {self.sigma_hi}")
        if self.n_kernels < 2:
            raise ValueError(f"n_kernels must be >= 2, got {self.n_kernels}")
        if not (0 < self.gate_frac <= 0.5):
            raise ValueError(f"gate_frac must be in (0, 0.5], got {self.gate_frac}")
        self.centres = np.linspace(self.sigma_lo, self.sigma_hi, self.n_kernels)
        spacing = self.centres[1] - self.centres[0]
        self._neg_h = np.log(self.overlap) / spacing**2

    @property
    def n_columns(self) -> int:
        return self.n_kernels + sum(g.W.shape[1] for g in self.groups)

    def raw(self, sigma: np.ndarray) -> np.ndarray:
        """Phi(sigma) (T, n_kernels): raw Gaussians at sigma clipped to the window."""
        sc = np.clip(np.asarray(sigma, dtype=float), self.sigma_lo, self.sigma_hi)[:, None]
        arg = sc - self.centres
        np.square(arg, out=arg)
        arg *= self._neg_h
        phi = np.zeros_like(arg)
        np.exp(arg, out=phi, where=arg > -37.0)
        return phi

    def gate(self, sigma: np.ndarray) -> np.ndarray:
        """g(sigma) (T,): 0 outside the window, 1 inside, C2 ramps at the ends."""
        sigma = np.asarray(sigma, dtype=float)
        ramp = self.gate_frac * (self.sigma_hi - self.sigma_lo)
        return smoothstep((sigma - self.sigma_lo) / ramp) * smoothstep((self.sigma_hi - sigma) / ramp)

    def design(self, sigma: np.ndarray, n_groups: int | None = None) -> np.ndarray:
        """Design matrix Xi(sigma) (T, n_columns) with the first ``n_groups`` groups."""
        groups = self.groups if n_groups is None else self.groups[:n_groups]
        phi = self.raw(sigma)
        g = self.gate(sigma)
        etas = [grp.features(phi) for grp in groups]
        if self.normalise == "rbf":
            scale = g / phi.sum(axis=1)
        else:  # eq. (14): the normaliser includes the enhancement nodes
            denom = phi.sum(axis=1) + sum(e.sum(axis=1) for e in etas) if etas else phi.sum(axis=1)
            scale = g / denom
        cols = [phi] + etas
        X = np.hstack(cols) if len(cols) > 1 else phi.copy()
        X *= scale[:, None]
        return X

    def group_columns(self, sigma: np.ndarray, j: int) -> np.ndarray:
        """Columns of group j alone under the "rbf" normalisation (T, p)."""
        if self.normalise != "rbf":
            raise ValueError("group columns are separable only with normalise='rbf'")
        phi = self.raw(sigma)
        scale = self.gate(sigma) / phi.sum(axis=1)
        return self.groups[j].features(phi) * scale[:, None]

    def to_dict(self) -> dict:
        return {
            "sigma_lo": self.sigma_lo, "sigma_hi": self.sigma_hi,
            "n_kernels": self.n_kernels, "normalise": self.normalise,
            "gate_frac": self.gate_frac, "overlap": self.overlap,
            "node_scale": self.node_scale,
            "groups": [g.to_dict() for g in self.groups],
        }

    @classmethod
    def from_dict(cls, d: dict) -> ReactiveBasis:
        groups = [EnhancementGroup.from_dict(g) for g in d["groups"]]
        return cls(float(d["sigma_lo"]), float(d["sigma_hi"]), int(d["n_kernels"]),
                   str(d["normalise"]), float(d["gate_frac"]), float(d["overlap"]),
                   float(d["node_scale"]), groups)


@dataclass(frozen=True)
class LearningCurvePoint:
    """Fit quality after ``groups`` enhancement groups (``columns`` in all):
    forcing RMS error relative to the targets' RMS, and the path RMSE (m) of the
    position channels that the forcing error causes.

    ``update`` is 0 for the points of a batch learn and n for those of a
    skill's n-th incremental update: such a point is the fit with ``groups``
    groups, evaluated on the class-mean targets of every demonstration learned
    up to and including that update."""

    groups: int
    columns: int
    forcing_rel_rmse: float
    path_rmse_m: float
    update: int = 0


@dataclass
class ReactiveFit:
    """Result of :func:`fit_reactive`.

    Attributes:
        basis: the shared basis (with the groups that were added).
        class_weights: (K, n_columns, c) weights theta_k of each class.
        ranks: style rank r_a per output channel.
        style_coefficients: per channel a, (K, r_a) lambda_k.
        curve: learning curve, one point per group count.
    """

    basis: ReactiveBasis
    class_weights: np.ndarray
    ranks: list[int]
    style_coefficients: list[np.ndarray]
    curve: list[LearningCurvePoint]


def fit_reactive(
    sigma: np.ndarray,
    targets: np.ndarray,
    basis: ReactiveBasis,
    zoh: ZohFilter,
    *,
    position_channels: Sequence[int] = (0, 1, 2),
    group_size: int = 10,
    max_groups: int = 20,
    tol_m: float = 3e-4,
    min_gain: float = 0.02,
    ridge: float = 1e-8,
    rank: int | None = None,
    energy: float = 0.999,
    seed: int = 0,
    keep_groups: bool = False,
) -> ReactiveFit:
    """Learn K reactive styles on a shared basis, adding enhancement groups.

    Args:
        sigma: (N,) common grid of the obstacle-relative phase, evenly spaced by
            the normalised-time step of ``zoh`` (zoh.h).
        targets: (K, N, c) class-mean forcing targets Delta f^Tar on that grid.
        basis: the basis to extend (its ``groups`` list is changed in place).
        zoh: discretised DMP transformation system (normalised time), used to
            measure the path error a forcing error causes.
        position_channels: channels of ``targets`` that are positions (m).
        group_size: enhancement nodes per group (p).
        max_groups: cap on the groups added.
        tol_m: stop when the path RMSE is at or below this (m).
        min_gain: also stop when three more groups improved the path RMSE by
            less than this fraction (the rest is noise of the demonstrations).
        ridge: ridge relative to the mean diagonal of the group-free Gram
            matrix (then fixed, so every addition solves the same regularised
            problem; it does not depend on the targets).
        rank: style rank for every channel; None chooses it by ``energy``.
        seed: seed of the enhancement groups (group j uses seed + j).
        keep_groups: False (a batch fit) starts from no group. True (an
            incremental update) keeps the basis's groups as the first ones
            the stopping rule visits: group j is the stored one where it exists
            and ``make_group_from_seed(seed + j)`` after that, which is the
            group a batch fit would make (the stored groups came from those
            seeds), so both walk the same columns.

    **One stopping rule for batch and update.** The curve is evaluated at
    every group count g = 0, 1, ... in turn and the rule (``tol_m``,
    ``min_gain`` over three groups, ``max_groups``) decides after each point
    whether to go on. A kept group is not refitted: the regularised Gram
    matrix of all the kept columns is factorised once (block Cholesky, the
    same chain of :meth:`IncrementalRidge.add_columns` a batch fit runs), and
    the weights of a prefix of g groups are two triangular solves on the
    factor's leading block (:meth:`IncrementalRidge.prefix_weights`); past the
    kept groups, new groups are appended with ``add_columns``; where the rule
    stops before the kept groups run out, the rest are dropped from ``basis``.
    Given the same targets, a fit with ``keep_groups=True`` therefore ends with
    the group count and weights a batch fit ends with.

    The factor is rebuilt from the basis at each call, not stored in the skill
    file: for the synthetic Table I skill (1193 grid points, 72 columns) the
    rebuild takes about 4 ms of a 45-90 ms update, while storing it would add
    80 KB of JSON (0.9 MB at 20 groups) and a second description of the basis
    that a loader would have to check against the first.

    Returns a :class:`ReactiveFit`.
    """
    sigma = np.asarray(sigma, dtype=float)
    targets = np.asarray(targets, dtype=float)
    if targets.ndim != 3 or targets.shape[1] != sigma.shape[0]:
        raise ValueError(f"targets must have shape (K, {sigma.shape[0]}, c), got {targets.shape}")
    if not np.all(np.isfinite(targets)):
        raise ValueError("reactive targets contain NaN or inf")
    K, N, c = targets.shape
    if not keep_groups:
        basis.groups.clear()
    ranks, lambdas, Y = _styles(targets, rank, energy)
    offsets = np.cumsum([0] + ranks)

    def class_weights(W: np.ndarray) -> np.ndarray:
        out = np.empty((K, W.shape[0], c))
        for a in range(c):
            Wa = W[:, offsets[a]:offsets[a + 1]]  # (cols, r_a)
            out[:, :, a] = (Wa @ lambdas[a].T).T
        return out

    t_rms = float(np.sqrt(np.mean(targets**2))) or 1.0
    pos = list(position_channels)

    def evaluate(X: np.ndarray, W: np.ndarray, groups: int) -> LearningCurvePoint:
        # the classes' fits through the base targets' fit: X theta_k[:, a] =
        # (X W_a) lambda_a[k], one BLAS product instead of K
        XW = X @ W  # (N, sum r)
        fit = np.empty((K, N, c))
        for a in range(c):
            fit[:, :, a] = (XW[:, offsets[a]:offsets[a + 1]] @ lambdas[a].T).T
        err = fit - targets
        f_rel = float(np.sqrt(np.mean(err**2))) / t_rms
        if pos:
            e = err[:, :, pos].transpose(1, 0, 2).reshape(N, -1)
            dx, _ = zoh.run(e, np.zeros(e.shape[1]), np.zeros(e.shape[1]))
            p_rmse = float(np.sqrt(np.mean(dx**2)))
        else:
            p_rmse = 0.0
        return LearningCurvePoint(groups, X.shape[1], f_rel, p_rmse)

    X0 = basis.design(sigma, n_groups=0)
    G0 = X0.T @ X0
    lam = ridge * float(np.trace(G0)) / G0.shape[0]
    prefixes = (_CholeskyPrefixes if basis.normalise == "rbf" else _Refits)(basis, sigma, X0, Y, lam)
    curve = [evaluate(*prefixes.solve(0), 0)]
    g = 0
    while curve[-1].path_rmse_m > tol_m and g < max_groups and _improving(curve, min_gain):
        if g == len(basis.groups):
            basis.groups.append(make_group_from_seed(seed + g, basis.n_kernels, group_size,
                                                     weight_scale=basis.node_scale))
            prefixes.append(g)
        g += 1
        curve.append(evaluate(*prefixes.solve(g), g))
    del basis.groups[g:]
    _, W = prefixes.solve(g)
    return ReactiveFit(basis, class_weights(W), ranks, lambdas, curve)


def _improving(curve: Sequence[LearningCurvePoint], min_gain: float) -> bool:
    """False when the last three groups improved the path RMSE by less than ``min_gain``."""
    if len(curve) < 4:
        return True
    return curve[-1].path_rmse_m < (1.0 - min_gain) * curve[-4].path_rmse_m


def _styles(targets: np.ndarray, rank: int | None,
            energy: float) -> tuple[list[int], list[np.ndarray], np.ndarray]:
    """Eq. (27) per channel: ranks r_a, style coefficients (K, r_a) and the
    stacked base targets Y (N, sum r_a)."""
    ranks: list[int] = []
    lambdas: list[np.ndarray] = []
    base_cols: list[np.ndarray] = []
    for a in range(targets.shape[2]):
        M = targets[:, :, a].T  # (N, K)
        U, S, Vt = np.linalg.svd(M, full_matrices=False)
        if rank is not None:
            r = int(min(rank, len(S)))
        else:
            e = np.cumsum(S**2)
            total = e[-1]
            r = 1 if total <= 0 else int(np.searchsorted(e, energy * total) + 1)
            r = min(r, len(S))
        ranks.append(r)
        lambdas.append(Vt[:r].T.copy())  # (K, r)
        base_cols.append(U[:, :r] * S[:r])  # (N, r)
    return ranks, lambdas, np.hstack(base_cols)


class _CholeskyPrefixes:
    """Ridge weights of every prefix of the basis's groups, "rbf" normalisation:
    one block-Cholesky factor of all the groups' columns, prefix solves on its
    leading blocks."""

    def __init__(self, basis: ReactiveBasis, sigma: np.ndarray, X0: np.ndarray,
                 Y: np.ndarray, lam: float) -> None:
        self._basis, self._sigma = basis, sigma
        self._solver = IncrementalRidge(X0, Y, lam)
        for j in range(len(basis.groups)):
            self.append(j)

    def append(self, j: int) -> None:
        self._solver.add_columns(self._basis.group_columns(self._sigma, j))

    def solve(self, g: int) -> tuple[np.ndarray, np.ndarray]:
        """(design (N, c_g), weights (c_g, k)) with the first g groups."""
        W = self._solver.prefix_weights(g + 1)
        return self._solver.design_matrix[:, :W.shape[0]], W


class _Refits:
    """Ridge weights of every prefix of the basis's groups, "paper"
    normalisation: the normaliser changes with every group, so each prefix is
    its own batch fit."""

    def __init__(self, basis: ReactiveBasis, sigma: np.ndarray, X0: np.ndarray,
                 Y: np.ndarray, lam: float) -> None:
        self._basis, self._sigma, self._Y, self._lam = basis, sigma, Y, lam
        self._last: tuple[int, np.ndarray, np.ndarray] | None = None

    def append(self, j: int) -> None:
        """Nothing to extend: :meth:`solve` builds each prefix's design."""

    def solve(self, g: int) -> tuple[np.ndarray, np.ndarray]:
        if self._last is None or self._last[0] != g:
            X = self._basis.design(self._sigma, n_groups=g)
            self._last = (g, X, ridge_solve(X, self._Y, self._lam))
        return self._last[1], self._last[2]
