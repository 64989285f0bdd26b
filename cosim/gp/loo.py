"""The closed-form leave-one-out (LOO) objective of the GP fit and its gradient, batched.

The hyper-parameters ``alpha = (gamma_s, noise_mps)`` (and ``signal_mps`` when the signal is
learned) maximise the LOO log predictive probability, in closed form (Rasmussen & Williams,
*GPML*, Sec. 5.4.2, eqs. 5.10-5.13)::

    mu_i = y_i - [K^-1 y]_i / [K^-1]_ii,       sigma_i^2 = 1 / [K^-1]_ii,
    L = sum_i -0.5 log sigma_i^2 - (y_i - mu_i)^2 / (2 sigma_i^2) - 0.5 log(2 pi),

(``y = v - m(t)``, ``K = K_r + noise^2 I``, see :mod:`cosim.gp.model` for the kernel and the mean
functions) with its analytic gradient (eq. 5.13) with respect to the log-parameters. The mean
function is computed from all ``n`` samples once and is *not* re-estimated for each left-out
sample (standard practice; the explicit-refit test in ``tests/test_gp.py`` uses the same
convention).

:func:`loo_objective` is the checked public form; :class:`NegLOO` binds the residuals of a batch
and evaluates ``-L`` and its gradient for every row in one pass of stacked ``n x n`` linear
algebra, as the objective callback of :func:`cosim.gp.optimise.minimise_batch`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._linalg import inv_stacked
from .model import (
    _MEANS,
    MeanKind,
    _as_float_array,
    _check_positive,
    _check_times,
    _mean_coefficients,
    _residuals,
)

__all__ = ["NegLOO", "loo_objective"]

_LOG_2PI = math.log(2.0 * math.pi)


def _sq_dists(t: np.ndarray) -> np.ndarray:
    return (t[:, None] - t[None, :]) ** 2


def _loo_batch(
    d2: np.ndarray, y: np.ndarray, x: np.ndarray, s2_fixed: float
) -> tuple[np.ndarray, np.ndarray]:
    """LOO log predictive probability and its gradient w.r.t. the log-parameters.

    ``d2`` (n, n) squared time differences; ``y`` (B, n) residuals; ``x`` (B, p) log-parameters
    ``(log gamma, log noise[, log s])``. Returns ``L`` (B,) and ``dL/dx`` (B, p). Non-finite
    values are returned as they come (the caller checks).

    With ``a = K^-1 y`` and ``d = diag(K^-1)`` (GPML eqs. 5.10-5.12)::

        L = sum_i 0.5 log d_i - 0.5 a_i^2 / d_i - 0.5 log(2 pi)

    and eq. 5.13, ``dL/dth = sum_i [a_i (Z a)_i - 0.5 (1 + a_i^2/d_i) (Z K^-1)_ii] / d_i`` with
    ``Z = K^-1 dK/dth``, is evaluated as ``sum(dK/dth * H)`` with the single matrix
    ``H = K^-1 (b a^T - c K^-1)``, ``b = a / d``, ``c = 0.5 (1 + a^2/d) / d`` (rows i), which
    serves every parameter: ``dK/dlog gamma = K_r D^2 / gamma^2``, ``dK/dlog noise = 2 noise^2 I``,
    ``dK/dlog s = 2 K_r``.
    """
    f, g = _neg_loo_batch(d2, y[:, :, None], x, s2_fixed, np.eye(d2.shape[0]))
    return -f, -g


def _neg_loo_batch(
    d2: np.ndarray, y3: np.ndarray, x: np.ndarray, s2_fixed: float, eye: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``-L`` and ``-dL/dx`` (the CG minimises) for residuals ``y3`` (B, n, 1); see _loo_batch.

    With ``H2 = K^-1 ((1 + a^2/d) / d * K^-1 - 2 b a^T) = -2 H``:
    ``d(-L)/dth = sum(dK/dth * H2) / 2``.
    """
    n = d2.shape[0]
    bsize, p = x.shape
    t1 = d2 * (-0.5 * np.exp(-2.0 * x[:, 0]))[:, None, None]  # -D^2 / (2 gamma^2)
    kr = np.exp(t1)
    if p == 3:
        kr *= np.exp(2.0 * x[:, 2])[:, None, None]
    elif s2_fixed != 1.0:
        kr *= s2_fixed
    noise2 = np.exp(2.0 * x[:, 1])
    kinv = inv_stacked(kr + noise2[:, None, None] * eye)
    a = np.matmul(kinv, y3)  # (B, n, 1)
    dg = kinv.diagonal(axis1=1, axis2=2)[:, :, None]  # (B, n, 1) diag(K^-1)
    b = a / dg
    ab = a * b  # a_i^2 / d_i
    f = 0.5 * (ab - np.log(dg)).sum((1, 2)) + (0.5 * n * _LOG_2PI)
    h2 = np.matmul(kinv, ((1.0 + ab) / dg) * kinv - 2.0 * (b * np.swapaxes(a, 1, 2)))
    g = np.empty((bsize, p))
    g[:, 0] = -(t1 * kr * h2).sum((1, 2))  # dK/dlog gamma = K_r D^2 / gamma^2 = -2 t1 K_r
    g[:, 1] = noise2 * h2.trace(axis1=1, axis2=2)  # dK/dlog noise = 2 noise^2 I
    if p == 3:
        g[:, 2] = (kr * h2).sum((1, 2))  # dK/dlog s = 2 K_r
    return f, g


def loo_objective(
    times_s: Any,
    speeds_mps: Any,
    params: Any,
    *,
    mean: MeanKind = "centred",
    signal_mps: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form leave-one-out log predictive probability and its gradient (GPML 5.10-5.13).

    Parameters
    ----------
    times_s : array_like, shape (n,)
        Sample times (s).
    speeds_mps : array_like, shape (n,) or (B, n)
        Sampled speeds (m/s); the mean function is removed first (see the module docstring).
    params : array_like, shape (p,) or (B, p)
        ``(gamma_s, noise_mps)`` (signal fixed at ``signal_mps``) or
        ``(gamma_s, noise_mps, signal_mps)`` (p = 3: the signal is a parameter too).
    mean : {"centred", "zero", "linear"}, optional
        Mean function. Default ``"centred"``.
    signal_mps : float, optional
        Signal std when ``p == 2`` (m/s). Default 1.

    Returns
    -------
    value : ndarray, shape () or (B,)
        ``L = sum_i log p(v_i | v_-i)`` (nats).
    grad : ndarray, shape (p,) or (B, p)
        ``dL / d log(params)`` (nats).
    """
    t = _check_times(times_s, min_len=2)
    v = _as_float_array(speeds_mps, "speeds_mps")
    th = _as_float_array(params, "params")
    if v.ndim not in (1, 2) or v.shape[-1] != t.size:
        raise ValueError(f"speeds_mps must have shape (n,) or (B, n) with n={t.size}")
    if th.ndim not in (1, 2) or th.shape[-1] not in (2, 3) or not (th > 0).all():
        raise ValueError("params must have shape (p,) or (B, p), p in (2, 3), positive")
    if mean not in _MEANS:
        raise ValueError(f"mean must be one of {_MEANS}, got {mean!r}")
    signal = _check_positive("signal_mps", signal_mps)
    single = v.ndim == 1 and th.ndim == 1
    v2 = np.atleast_2d(v)
    x2 = np.log(np.atleast_2d(th))
    bsize = max(v2.shape[0], x2.shape[0])
    v2 = np.broadcast_to(v2, (bsize, t.size))
    x2 = np.ascontiguousarray(np.broadcast_to(x2, (bsize, th.shape[-1])))
    with np.errstate(all="ignore"):
        y = _residuals(t, v2, _mean_coefficients(t, v2, mean))
        val, g = _loo_batch(_sq_dists(t), y, x2, signal * signal)
    if single:
        return val[0], g[0]
    return val, g


@dataclass(frozen=True, slots=True)
class NegLOO:
    """``-L`` and its gradient for a batch of residual windows: the fit's objective callback.

    Parameters
    ----------
    d2 : ndarray, shape (n, n)
        Squared differences of the sample times (s^2).
    y3 : ndarray, shape (B, n, 1)
        Residuals ``v - m(t)`` per row (m/s).
    s2_fixed : float
        Signal variance ``s^2`` when it is not a parameter (m^2/s^2).
    eye : ndarray, shape (n, n)
        The identity (precomputed).
    """

    d2: np.ndarray
    y3: np.ndarray
    s2_fixed: float
    eye: np.ndarray

    def __call__(
        self, x: np.ndarray, rows: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Objective to *minimise* (-L, nats) and its gradient at ``x`` (B, p), sanitised.

        ``x`` holds the log-parameters ``(log gamma, log noise[, log s])`` per row. ``rows``
        (bool mask) restricts the work to those rows when it leaves some out; the others get
        ``f = inf``, ``g = 0`` (the caller ignores them). Every row's values depend on that row
        alone (per-matrix linear algebra, row-wise reductions), so restricting changes no bit.
        A row whose value or gradient is not finite gets ``f = inf`` (worse than anything) and
        ``g = 0``.
        """
        if rows is None:
            return _sanitised(*_neg_loo_batch(self.d2, self.y3, x, self.s2_fixed, self.eye))
        idx = rows.nonzero()[0]
        if idx.size == rows.size:
            return _sanitised(*_neg_loo_batch(self.d2, self.y3, x, self.s2_fixed, self.eye))
        fi, gi = _sanitised(*_neg_loo_batch(self.d2, self.y3[idx], x[idx], self.s2_fixed,
                                            self.eye))
        f = np.full(rows.size, np.inf)
        g = np.zeros(x.shape)
        f[idx] = fi
        g[idx] = gi
        return f, g

    def stacked(self, xa: np.ndarray, xb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The objective at two points per row in one call: rows of ``xa``, then rows of ``xb``."""
        y3 = np.concatenate([self.y3, self.y3])
        f, g = _neg_loo_batch(self.d2, y3, np.concatenate([xa, xb]), self.s2_fixed, self.eye)
        return _sanitised(f, g)


def _sanitised(f: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Non-finite objective or gradient: ``f = inf`` (worse than anything), ``g = 0``."""
    finite = np.isfinite(f + g.sum(1))
    if not finite.all():
        bad = ~finite
        f[bad] = np.inf
        g[bad] = 0.0
    return f, g
