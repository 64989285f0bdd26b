"""The GP fit: options and bounds, the seed grid and warm starts, single and batched fits.

The hyper-parameters ``(gamma_s, noise_mps)`` (and ``signal_mps`` when ``learn_signal``) maximise
the closed-form leave-one-out log predictive probability ``L`` (:mod:`cosim.gp.loo`), by nonlinear
conjugate gradient (Polak-Ribiere+, strong-Wolfe line search) on ``-L`` over the log-parameters,
inside box bounds (:func:`cosim.gp.optimise.minimise_batch`: an active-set projection, a parameter
at a bound whose gradient points outwards is frozen and the CG restarts when that set changes).
Default bounds (options ``gamma_bounds_s``, ``noise_bounds_mps``, ``signal_bounds_mps``):

* ``gamma_s`` in [0.05, 20] s: from half the sample spacing to 50 windows; beyond 20 s the kernel
  matrix of a 0.4 s window is numerically a constant;
* ``noise_mps`` in [1e-3, 2] m/s: the lower bound keeps ``K`` well conditioned (``cond(K) < 1e7``
  for ``s = 1``) and is the optimum of noise-free smooth data; 2 m/s is far above any speed sensor;
* ``signal_mps`` in [1e-2, 1e2] m/s (only when ``learn_signal``).

The fit is warm-started from ``init`` (the sender's previous fit, as the simulator does) or from
``gamma_init_s = 1`` s, ``noise_init_mps = 0.1`` m/s, and by default seeded from a grid (see
:class:`GPFitter`). A fit never raises for numerical reasons on finite inputs: when the objective
at the start is not finite (e.g. speeds of 1e200 m/s), the init parameters are kept and the status
is :attr:`FitStatus.FALLBACK` (``fit_ok`` is False; the batch API returns a per-row ``ok`` mask).
Constant speeds (including a standstill at exactly 0) are not trouble: the optimum is at the
bounds (longest ``gamma``, smallest noise) and the forecast is that constant with a tiny standard
deviation. Invalid inputs (wrong shapes, non-finite values, bad option values) raise
``ValueError`` naming the argument; unknown option names raise ``TypeError``.

Performance: the simulator fits every vehicle that beacons at the same instant in one call: hold
a :class:`GPFitter` (it precomputes the seed grid once, ~1 ms) and call :meth:`GPFitter.fit_batch`
(:func:`fit_gp_batch` is the one-shot equivalent). The CG and its line search run vectorised over
the batch (stacked 5x5 linear algebra, one objective evaluation per round for every running row)
with per-row step lengths and termination. ``cosim/bench/gp.py`` measures it against a naive
``scipy.optimize.minimize(method="CG")`` per vehicle (``docs/benchmarks.md``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._linalg import cholesky_stacked, inv_stacked
from .loo import _LOG_2PI, NegLOO, _sq_dists
from .model import (
    _MEANS,
    FitStatus,
    GPModel,
    MeanKind,
    _as_float_array,
    _check_positive,
    _check_times,
    _mean_coefficients,
    _model_constants,
    _ModelConstants,
    _readonly,
    _residuals,
    _robust_cholesky,
)
from .optimise import CGOptions, CGStatus, minimise_batch

__all__ = ["FitStatus", "GPBatchFit", "GPFitOptions", "GPFitter", "fit_gp", "fit_gp_batch"]

# the optimiser's status codes are FitStatus codes (tests/test_gp.py checks that they agree)
_FALLBACK = int(CGStatus.NOT_FINITE)


# --------------------------------------------------------------------------------------------
# options


def _check_bounds(name: str, value: Any) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high), got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= hi):
        raise ValueError(f"{name} must satisfy 0 < low <= high < inf, got {value!r}")
    return lo, hi


@dataclass(frozen=True, slots=True, kw_only=True)
class GPFitOptions:
    """Options of :func:`fit_gp` and :func:`fit_gp_batch` (all keyword-only, validated).

    Parameters
    ----------
    mean : {"centred", "zero", "linear"}
        Mean function (see the module docstring). Default ``"centred"``.
    learn_signal : bool
        Also learn the signal standard deviation ``s``. Default False (``s = signal_mps``).
    signal_mps : float
        Signal standard deviation ``s`` when it is not learned (m/s). Default 1 (the paper).
    gamma_init_s, noise_init_mps, signal_init_mps : float
        Starting point when no ``init`` is given: length-scale (s), noise std (m/s) and signal
        std (m/s, only with ``learn_signal``; ``None`` means ``signal_mps``).
        Defaults 1 s, 0.1 m/s, None.
    gamma_bounds_s, noise_bounds_mps, signal_bounds_mps : tuple of float
        Box bounds ``(low, high)``: defaults (0.05, 20) s, (1e-3, 2) m/s, (1e-2, 100) m/s.
        Starting points outside are clipped into them.
    max_iter : int
        Maximum CG iterations per fit. Default 50.
    gtol : float
        Convergence when the infinity norm of the projected gradient of the LOO log probability
        with respect to the log-parameters is at most ``gtol`` (nats). Default 1e-5.
    ftol : float
        Convergence when an iteration improves the objective by at most
        ``ftol * max(1, |L|)``. Default 1e-13.
    max_line_search : int
        Maximum objective evaluations per line search. Default 20.
    grid_points : tuple of int or None
        Seed grid: points along log gamma and log noise (bounds included) at which the LOO
        objective is evaluated before the CG, which starts from the best grid point if it beats
        the warm start (see :class:`GPFitter`). ``None`` disables it (pure warm-started CG, as
        in the paper). Default (40, 24).
    grid_points_signal : int
        Seed-grid points along log signal (only with ``learn_signal``). Default 8.
    """

    mean: MeanKind = "centred"
    learn_signal: bool = False
    signal_mps: float = 1.0
    gamma_init_s: float = 1.0
    noise_init_mps: float = 0.1
    signal_init_mps: float | None = None
    gamma_bounds_s: tuple[float, float] = (0.05, 20.0)
    noise_bounds_mps: tuple[float, float] = (1e-3, 2.0)
    signal_bounds_mps: tuple[float, float] = (1e-2, 100.0)
    max_iter: int = 50
    gtol: float = 1e-5
    ftol: float = 1e-13
    max_line_search: int = 20
    grid_points: tuple[int, int] | None = (40, 24)
    grid_points_signal: int = 8

    def __post_init__(self) -> None:
        if self.mean not in _MEANS:
            raise ValueError(f"mean must be one of {_MEANS}, got {self.mean!r}")
        if not isinstance(self.learn_signal, bool | np.bool_):
            raise ValueError(f"learn_signal must be a bool, got {self.learn_signal!r}")
        _check_positive("signal_mps", self.signal_mps)
        _check_positive("gamma_init_s", self.gamma_init_s)
        _check_positive("noise_init_mps", self.noise_init_mps)
        if self.signal_init_mps is not None:
            _check_positive("signal_init_mps", self.signal_init_mps)
        for name in ("gamma_bounds_s", "noise_bounds_mps", "signal_bounds_mps"):
            object.__setattr__(self, name, _check_bounds(name, getattr(self, name)))
        for name, low in (("max_iter", 0), ("max_line_search", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
        if self.grid_points is not None:
            try:
                pts = tuple(int(m) for m in self.grid_points)
            except (TypeError, ValueError):
                pts = ()
            if len(pts) != 2 or min(pts) < 2:
                raise ValueError(
                    f"grid_points must be None or two ints >= 2, got {self.grid_points!r}"
                )
            object.__setattr__(self, "grid_points", pts)
        if (
            isinstance(self.grid_points_signal, bool)
            or not isinstance(self.grid_points_signal, int | np.integer)
            or self.grid_points_signal < 2
        ):
            raise ValueError(
                f"grid_points_signal must be an int >= 2, got {self.grid_points_signal!r}"
            )
        for name in ("gtol", "ftol"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite float >= 0, got {value!r}")

    @property
    def n_params(self) -> int:
        """Number of learned hyper-parameters (2, or 3 with ``learn_signal``)."""
        return 3 if self.learn_signal else 2

    def log_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of the log-parameters, each of shape ``(n_params,)``."""
        pairs = [self.gamma_bounds_s, self.noise_bounds_mps]
        if self.learn_signal:
            pairs.append(self.signal_bounds_mps)
        arr = np.log(np.array(pairs, dtype=float))
        return arr[:, 0].copy(), arr[:, 1].copy()

    def init_params(self) -> np.ndarray:
        """Default starting parameters ``(gamma_s, noise_mps[, signal_mps])``."""
        vals = [self.gamma_init_s, self.noise_init_mps]
        if self.learn_signal:
            vals.append(self.signal_mps if self.signal_init_mps is None else self.signal_init_mps)
        return np.array(vals, dtype=float)


_DEFAULT_OPTIONS = GPFitOptions()
_OPTION_NAMES = frozenset(f.name for f in dataclasses.fields(GPFitOptions))


def _resolve_options(
    func: str, options: GPFitOptions | None, overrides: dict[str, Any]
) -> GPFitOptions:
    base = _DEFAULT_OPTIONS if options is None else options
    if not isinstance(base, GPFitOptions):
        raise ValueError(f"options must be a GPFitOptions, got {type(base).__name__}")
    if not overrides:
        return base
    unknown = sorted(set(overrides) - _OPTION_NAMES)
    if unknown:
        raise TypeError(
            f"{func}() got unknown option(s) {unknown}; valid options: {sorted(_OPTION_NAMES)}"
        )
    return dataclasses.replace(base, **overrides)


# --------------------------------------------------------------------------------------------
# results and fitting


@dataclass(frozen=True, slots=True, eq=False)
class GPBatchFit:
    """Result of :meth:`GPFitter.fit_batch` / :func:`fit_gp_batch`: one fitted GP per row.

    Attributes
    ----------
    times_s : ndarray, shape (n,)
        Shared sample times (s).
    speeds_mps : ndarray, shape (B, n)
        Sampled speeds (m/s).
    params : ndarray, shape (B, p)
        ``(gamma_s, noise_mps)`` per row, plus ``signal_mps`` when the signal was learned; pass
        it as ``init_params`` of the next fit to warm-start.
    signal_mps : ndarray, shape (B,)
        Signal std used per row (m/s): learned, or the fixed option.
    ok : ndarray of bool, shape (B,)
        False where numerical trouble made the row keep its init parameters.
    status : ndarray of int8, shape (B,)
        :class:`FitStatus` codes.
    iterations : ndarray of int, shape (B,)
        CG iterations per row.
    evaluations : ndarray of int, shape (B,)
        Objective-and-gradient evaluations per row: the start, the best seed-grid point (when
        the grid is on) and the CG's; the grid's value-only evaluations are not counted.
    seeded : ndarray of bool, shape (B,)
        Rows whose CG started from the best seed-grid point instead of ``init`` (it was better).
    loo_log_prob : ndarray, shape (B,)
        LOO log predictive probability at ``params`` (nats); ``nan`` for fallback rows whose
        objective is not finite.
    mean : str
        Mean function.
    """

    times_s: np.ndarray
    speeds_mps: np.ndarray
    params: np.ndarray
    signal_mps: np.ndarray
    ok: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    evaluations: np.ndarray
    seeded: np.ndarray
    loo_log_prob: np.ndarray
    mean: str
    _coef: np.ndarray
    _alpha: np.ndarray
    _linv: np.ndarray
    _jitter: np.ndarray
    _consts: _ModelConstants

    def __len__(self) -> int:
        return self.params.shape[0]

    @property
    def gamma_s(self) -> np.ndarray:
        """Length-scales (s), shape (B,)."""
        return self.params[:, 0]

    @property
    def noise_mps(self) -> np.ndarray:
        """Noise standard deviations (m/s), shape (B,)."""
        return self.params[:, 1]

    @property
    def converged(self) -> np.ndarray:
        """Rows whose CG converged, shape (B,)."""
        return self.status == FitStatus.CONVERGED

    def model(self, b: int) -> GPModel:
        """The row-``b`` model, built from precomputed factors (no linear algebra)."""
        b = int(b)
        c0, c1 = self._coef[b]
        return GPModel._trusted(
            times_s=self.times_s,
            speeds_mps=self.speeds_mps[b],
            gamma_s=float(self.params[b, 0]),
            noise_mps=float(self.params[b, 1]),
            signal_mps=float(self.signal_mps[b]),
            mean=self.mean,
            coef=(float(c0), float(c1)),
            alpha=self._alpha[b],
            linv=self._linv[b],
            fit_status=FitStatus(int(self.status[b])),
            fit_iterations=int(self.iterations[b]),
            jitter=float(self._jitter[b]),
            consts=self._consts.row(b),
        )

    def models(self) -> list[GPModel]:
        """All row models."""
        return [self.model(b) for b in range(len(self))]


def _init_from_arg(init: Any, opts: GPFitOptions) -> np.ndarray:
    p = opts.n_params
    if init is None:
        return opts.init_params()
    if isinstance(init, GPModel):
        vals = [init.gamma_s, init.noise_mps, init.signal_mps][:p]
        if vals[1] <= 0.0:  # a given model may be noise-free; start at the lower bound
            vals[1] = opts.noise_bounds_mps[0]
        return np.array(vals, dtype=float)
    arr = _as_float_array(init, "init")
    if arr.shape != (p,) or not (arr > 0).all():
        raise ValueError(
            f"init must be a GPModel or {p} positive parameters "
            f"(gamma_s, noise_mps{', signal_mps' if p == 3 else ''}), got {arr!r}"
        )
    return arr


class GPFitter:
    """A reusable GP fitter for one set of sample times and options.

    Construction validates the options and precomputes what does not depend on the data: the
    squared time differences, the log-bounds and the seed grid (the kernel-matrix inverse at
    every grid point, 960 5x5 inverses by default, ~1 ms). Hold one per run (the simulator's
    sample times never change) and call :meth:`fit_batch` at every beacon instant.

    Fit, per row: the closed-form LOO log predictive probability is evaluated (value only, as a
    quadratic form in the residuals: one vector-matrix product per row) at every
    point of a log-spaced grid over the bounds (``grid_points`` per axis, bounds included); the
    CG starts from the best grid point if it beats ``init`` (checked with the exact objective),
    else from ``init``. The LOO objective of 5 samples is often bimodal (a narrow optimum at short
    ``gamma`` and minimal noise that interpolates the samples, and a broad one at long ``gamma``
    with the noise explaining the residuals); a purely local CG from the previous fit misses the
    better one in a few percent of windows (see ``docs/benchmarks.md``). ``grid_points=None``
    gives the paper's plain warm-started CG.

    Parameters
    ----------
    times_s : array_like, shape (n,)
        Sample times shared by every fit (s), n >= 2.
    options : GPFitOptions, optional
        Base options (default ``GPFitOptions()``).
    **overrides
        Any :class:`GPFitOptions` field.
    """

    __slots__ = ("_opts", "_cg_opts", "_t", "_d2", "_eye", "_lo", "_hi", "_blo", "_bhi", "_grid_x",
                 "_grid_m", "_grid_c", "_grid_iu")  # fmt: skip

    def __init__(
        self, times_s: Any, *, options: GPFitOptions | None = None, **overrides: Any
    ) -> None:
        opts = _resolve_options("GPFitter", options, overrides)
        t = _check_times(times_s, min_len=2)
        if opts.mean == "linear" and not np.ptp(t) > 0:
            raise ValueError("times_s must not all be equal with mean='linear'")
        self._opts = opts
        self._cg_opts = CGOptions(
            max_iter=opts.max_iter,
            gtol=opts.gtol,
            ftol=opts.ftol,
            max_line_search=opts.max_line_search,
        )
        self._t = _readonly(t.copy())
        self._d2 = _readonly(_sq_dists(t))
        self._eye = _readonly(np.eye(t.size))
        self._lo, self._hi = opts.log_bounds()
        pairs = [opts.gamma_bounds_s, opts.noise_bounds_mps, opts.signal_bounds_mps]
        self._blo = _readonly(np.array([b[0] for b in pairs[: opts.n_params]]))
        self._bhi = _readonly(np.array([b[1] for b in pairs[: opts.n_params]]))
        self._grid_x: np.ndarray | None = None
        self._grid_m: np.ndarray | None = None
        self._grid_c: np.ndarray | None = None
        self._grid_iu: tuple[np.ndarray, np.ndarray] = (np.empty(0, int), np.empty(0, int))
        if opts.grid_points:
            self._build_grid()

    def _build_grid(self) -> None:
        opts, n = self._opts, self._t.size
        sizes = list(opts.grid_points or ())
        if opts.learn_signal:
            sizes.append(opts.grid_points_signal)
        axes = [np.linspace(lo, hi, m) for lo, hi, m in zip(self._lo, self._hi, sizes, strict=True)]
        gx = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))
        if opts.learn_signal:
            s2 = np.exp(2.0 * gx[:, 2])
        else:
            s2 = np.full(gx.shape[0], opts.signal_mps**2)
        k = np.exp(-self._d2 / (2.0 * np.exp(2.0 * gx[:, 0]))[:, None, None]) * s2[:, None, None]
        k += np.exp(2.0 * gx[:, 1])[:, None, None] * np.eye(n)
        with np.errstate(all="ignore"):
            kinv = inv_stacked(k)
            dg = np.einsum("gii->gi", kinv)
            c = 0.5 * np.log(dg).sum(1) - 0.5 * n * _LOG_2PI
            # sum_i a_i^2 / d_i = y^T M y with M = K^-1 diag(1/d) K^-1: L = c - 0.5 y^T M y,
            # a linear form in the products y_i y_j (i <= j, off-diagonal ones counted twice)
            m = np.matmul(kinv / dg[:, None, :], kinv)
        iu, ju = np.triu_indices(n)
        w = -0.5 * m[:, iu, ju] * np.where(iu == ju, 1.0, 2.0)
        good = np.isfinite(c) & np.isfinite(w).all(1)
        self._grid_x = _readonly(gx[good])
        self._grid_m = _readonly(np.ascontiguousarray(w[good].T))
        self._grid_c = _readonly(c[good])
        self._grid_iu = (_readonly(iu), _readonly(ju))

    @property
    def options(self) -> GPFitOptions:
        """The fit options."""
        return self._opts

    @property
    def times_s(self) -> np.ndarray:
        """The sample times (s)."""
        return self._t

    def _grid_best(self, y: np.ndarray) -> np.ndarray:
        """Best seed-grid log-parameters (B, p) for residuals y (B, n)."""
        assert self._grid_m is not None and self._grid_c is not None and self._grid_x is not None
        iu, ju = self._grid_iu
        # a stack of vector-matrix products, (B, 1, 15) @ (15, G), not one (B, 15) @ (15, G)
        # product: matmul runs one BLAS call per stacked matrix, whose kernel (and so its
        # rounding) is chosen by the matrix shapes, the same for every row; a row's fit must
        # depend on that row alone (bit for bit, whatever else is in the batch)
        prods = (y[:, iu] * y[:, ju])[:, None, :]
        vals = np.matmul(prods, self._grid_m)[:, 0, :] + self._grid_c  # approximate LOO
        return self._grid_x[vals.argmax(1)]

    def fit_batch(self, speeds_mps: Any, init_params: Any = None) -> GPBatchFit:
        """Fit one GP per row of ``speeds_mps``, vectorised over the rows.

        Parameters
        ----------
        speeds_mps : array_like, shape (B, n)
            Speed samples at :attr:`times_s`, one vehicle per row (m/s).
        init_params : array_like, shape (B, p), optional
            Starting parameters per row, ``(gamma_s, noise_mps)`` or, with ``learn_signal``,
            ``(gamma_s, noise_mps, signal_mps)``: typically the previous fit's ``params``.
            Clipped into the bounds. Default: the options' ``*_init_*`` values for every row.

        Returns
        -------
        GPBatchFit

        Raises
        ------
        ValueError
            Wrong shapes or non-finite values, naming the argument.
        """
        n = self._t.size
        v = _as_float_array(speeds_mps, "speeds_mps")
        if v.ndim != 2 or v.shape[1] != n:
            raise ValueError(f"speeds_mps must have shape (B, {n}), got {v.shape}")
        p = self._opts.n_params
        if init_params is None:
            init = np.broadcast_to(self._opts.init_params(), (v.shape[0], p))
        else:
            init = _as_float_array(init_params, "init_params")
            if init.shape != (v.shape[0], p):
                raise ValueError(f"init_params must have shape {(v.shape[0], p)}, got {init.shape}")
            if not (init > 0).all():
                raise ValueError("init_params must be positive")
        with np.errstate(all="ignore"):
            return self._fit(v, init)

    def fit(self, speeds_mps: Any, init: GPModel | Sequence[float] | None = None) -> GPModel:
        """Fit the GP of one vehicle (see :func:`fit_gp`)."""
        v = _as_float_array(speeds_mps, "speeds_mps")
        if v.shape != self._t.shape:
            raise ValueError(
                f"speeds_mps must have the shape of times_s {self._t.shape}, got {v.shape}"
            )
        x0 = _init_from_arg(init, self._opts)
        with np.errstate(all="ignore"):
            return self._fit(v[None, :], x0[None, :]).model(0)

    def _fit(self, v: np.ndarray, init: np.ndarray) -> GPBatchFit:
        """Fit validated rows ``v`` (B, n) from validated positive parameters ``init`` (B, p)."""
        opts, t, d2, lo, hi = self._opts, self._t, self._d2, self._lo, self._hi
        bsize, n = v.shape
        coef = _mean_coefficients(t, v, opts.mean)
        y = _residuals(t, v, coef)
        fun = NegLOO(d2, y[:, :, None], opts.signal_mps**2, self._eye)
        x0 = np.minimum(np.maximum(np.log(init), lo), hi)
        if self._grid_x is not None and bsize > 0:
            # the exact objective at the start and at the best grid point, in one evaluation;
            # the grid point must win by a margin (ties, e.g. a start on a bound corner, keep the
            # start); a non-finite start loses to any finite grid value
            gx = self._grid_best(y)
            ff, gg = fun.stacked(x0, gx)
            f0, g0, fs, gs = ff[:bsize], gg[:bsize], ff[bsize:], gg[bsize:]
            seeded = fs < f0 - 1e-9 * (1.0 + np.abs(fs))
            n_start_evals = 1
            xs = np.where(seeded[:, None], gx, x0)
            f0 = np.where(seeded, fs, f0)
            g0 = np.where(seeded[:, None], gs, g0)
        else:
            f0, g0 = fun(x0)
            seeded = np.zeros(bsize, dtype=bool)
            xs = x0
            n_start_evals = 0
        # (a warm start that is already optimal, the common case at steady speed, runs no CG)
        res = minimise_batch(fun, xs, lo, hi, options=self._cg_opts, f0=f0, g0=g0)
        x, f, status, iters = res.x, res.f, res.status, res.iterations
        nevals = res.evaluations
        if n_start_evals:
            nevals += n_start_evals
        fb = status == _FALLBACK
        if fb.any():
            x[fb] = x0[fb]
            seeded &= ~fb
        params = np.exp(x)
        # exactly on the bounds that were reached
        np.copyto(params, self._blo, where=x <= lo)
        np.copyto(params, self._bhi, where=x >= hi)
        signal = params[:, 2].copy() if opts.learn_signal else np.full(bsize, opts.signal_mps)
        # factors for the models: K = L L^T, keep L^-1 and alpha = K^-1 y
        kr = np.exp(d2 * (-0.5 / params[:, 0] ** 2)[:, None, None])
        if opts.learn_signal or opts.signal_mps != 1.0:
            kr *= (signal**2)[:, None, None]
        chol = cholesky_stacked(kr + (params[:, 1] ** 2)[:, None, None] * self._eye)
        jitter = np.zeros(bsize)
        bad = ~np.isfinite(chol).all((1, 2))
        for b in np.flatnonzero(bad):  # only possible for pathological bounds
            chol[b], jitter[b] = _robust_cholesky(kr[b], params[b, 1] ** 2, signal[b] ** 2)
        linv = inv_stacked(chol)
        alpha = np.matmul(np.swapaxes(linv, 1, 2), np.matmul(linv, y[:, :, None]))[:, :, 0]
        loo = np.where(np.isfinite(f) & ~fb, -f, np.nan)
        ok = ~fb
        v = v.copy()
        consts = _model_constants(t, params[:, 0], signal, alpha, linv)
        for arr in (params, signal, status, iters, nevals, seeded, loo, coef, alpha, linv, jitter,
                    ok, v, *consts):  # fmt: skip
            arr.setflags(write=False)
        return GPBatchFit(
            times_s=t,
            speeds_mps=v,
            params=params,
            signal_mps=signal,
            ok=ok,
            status=status,
            iterations=iters,
            evaluations=nevals,
            seeded=seeded,
            loo_log_prob=loo,
            mean=opts.mean,
            _coef=coef,
            _alpha=alpha,
            _linv=linv,
            _jitter=jitter,
            _consts=consts,
        )


def fit_gp_batch(
    times_s: Any,
    speeds_mps: Any,
    init_params: Any = None,
    *,
    options: GPFitOptions | None = None,
    **overrides: Any,
) -> GPBatchFit:
    """Fit one GP per row of ``speeds_mps`` at once (shared sample times), vectorised.

    Same result as :func:`fit_gp` applied row by row: the CG runs vectorised across rows with
    per-row line searches and termination. Equivalent to
    ``GPFitter(times_s, options=options, **overrides).fit_batch(speeds_mps, init_params)``;
    hold a :class:`GPFitter` instead to amortise its precomputation over many calls.

    Parameters
    ----------
    times_s : array_like, shape (n,)
        Sample times shared by all rows (s), n >= 2.
    speeds_mps : array_like, shape (B, n)
        Speed samples, one vehicle per row (m/s).
    init_params : array_like, shape (B, p), optional
        Starting parameters per row (see :meth:`GPFitter.fit_batch`).
    options : GPFitOptions, optional
        Base options (default ``GPFitOptions()``).
    **overrides
        Any :class:`GPFitOptions` field, e.g. ``mean="linear"``, ``max_iter=20``.

    Returns
    -------
    GPBatchFit

    Raises
    ------
    ValueError
        Wrong shapes or non-finite values (naming the argument), or bad option values.
    TypeError
        Unknown option names.
    """
    fitter = GPFitter(times_s, options=_resolve_options("fit_gp_batch", options, overrides))
    return fitter.fit_batch(speeds_mps, init_params)


def fit_gp(
    times_s: Any,
    speeds_mps: Any,
    init: GPModel | Sequence[float] | np.ndarray | None = None,
    *,
    options: GPFitOptions | None = None,
    **overrides: Any,
) -> GPModel:
    """Fit the GP of one vehicle: maximise the closed-form LOO log predictive probability.

    Parameters
    ----------
    times_s : array_like, shape (n,)
        Sample times relative to the generation time (s), n >= 2.
    speeds_mps : array_like, shape (n,)
        Speed samples (m/s).
    init : GPModel or sequence of float, optional
        Warm start: the previous fit, or ``(gamma_s, noise_mps)`` (``(gamma_s, noise_mps,
        signal_mps)`` with ``learn_signal``). Clipped into the bounds. Default: the options'
        ``gamma_init_s``, ``noise_init_mps`` (and ``signal_init_mps``).
    options : GPFitOptions, optional
        Base options (default ``GPFitOptions()``).
    **overrides
        Any :class:`GPFitOptions` field (see there for defaults and bounds).

    Returns
    -------
    GPModel
        The fitted model; ``fit_status`` / ``fit_ok`` report the outcome (on numerical trouble
        the init parameters are kept and ``fit_ok`` is False; it never raises for that).

    Raises
    ------
    ValueError
        Wrong shapes or non-finite values (naming the argument), or bad option values.
    TypeError
        Unknown option names.
    """
    fitter = GPFitter(times_s, options=_resolve_options("fit_gp", options, overrides))
    return fitter.fit(speeds_mps, init)
