"""Batched bound-constrained nonlinear conjugate gradient, vectorised over independent rows.

:func:`minimise_batch` minimises ``B`` independent smooth objectives of ``p`` variables at once,
each inside the same box ``lower <= x <= upper``: row ``b`` of ``x`` is the point of problem ``b``.
It knows nothing of what it minimises: it only calls back ``f, g = fun(x, rows)`` for all rows'
current trial points, one call per round (see :data:`Objective`). The GP fit
(:mod:`cosim.gp.fitter`) uses it on the negative LOO objective over the log-parameters.

Method: nonlinear conjugate gradient (Polak-Ribiere+) with a strong-Wolfe line search, inside the
box by an active-set projection: a variable at a bound whose gradient points outwards is frozen
(projected gradient), the step is capped where the first free variable reaches its bound, and
the CG restarts when that set changes. Every row has its own line search, step lengths and
termination; see :class:`_CG` for the details.

A row converges when the infinity norm of its projected gradient is at most ``gtol`` or an
iteration improves its objective by at most ``ftol * max(1, |f|)``; rows whose start already
meets the gradient test cost no iteration (when every row does, nothing but that test runs).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

__all__ = ["CGOptions", "CGResult", "CGStatus", "Objective", "minimise_batch"]

Objective = Callable[[np.ndarray, np.ndarray | None], tuple[np.ndarray, np.ndarray]]
"""The objective callback ``f, g = fun(x, rows)``.

``x`` (B, p) holds one point per row and ``rows`` is ``None`` (every row) or a bool mask (B,)
of the rows whose values are needed (the others are ignored: a callback may skip their work and
return anything there). It returns the objective values ``f`` (B,) and their gradients ``g``
(B, p), fresh arrays the optimiser may keep. Where the objective cannot be evaluated it must
return ``f = +inf`` with a finite ``g`` (e.g. 0): such a trial is never accepted, and a row that
starts there is not optimised (:attr:`CGStatus.NOT_FINITE`).
"""


class CGStatus(IntEnum):
    """Outcome of :func:`minimise_batch` per row."""

    CONVERGED = 1
    """The projected gradient or the objective's decrease fell below the tolerance."""
    MAX_ITER = 2
    """``max_iter`` iterations were used; ``x`` is the best point found."""
    STALLED = 3
    """No step improved the objective any further (at machine precision); ``x`` is the best."""
    NOT_FINITE = 4
    """The objective at the start is not finite: the row was not optimised (``x = x0``)."""


# plain ints for the hot paths (enum attribute lookups cost microseconds)
_CONVERGED = int(CGStatus.CONVERGED)
_MAX_ITER = int(CGStatus.MAX_ITER)
_STALLED = int(CGStatus.STALLED)
_NOT_FINITE = int(CGStatus.NOT_FINITE)

_BOUND_TOL = 1e-10  # a variable this close to a bound counts as on it
_FEW_ROWS = 16  # accepted steps and new directions of at most this many rows: row by row
_FEW_RUN = 4  # rounds in which at most this many rows run: row by row (_CG._round_rows)
_C1 = 1e-4  # sufficient-decrease (Armijo) constant of the line search
_C2 = 0.1  # curvature constant of the strong Wolfe conditions (< 0.5 for CG)
_NO_BRACKET = np.array([np.inf, np.nan, np.nan])  # (a, f, dphi) of a missing high end (read-only)
_NO_BRACKET.setflags(write=False)
# ``if 1 in mask.tobytes()`` for ``if mask.any()`` on the 1-D bool masks of the CG loop, which tests
# a dozen per round: a bool array's bytes are 0 and 1, and the bytes copy of a few elements and
# a byte search cost a quarter of np.count_nonzero (its Python wrapper), a sixteenth of ndarray.any
# row-wise reductions as direct ufunc reductions: ndarray.max(1) etc. are these very calls behind
# a Python wrapper (the same results, bit for bit)
_row_max = np.maximum.reduce
_row_min = np.minimum.reduce
_row_any = np.logical_or.reduce


# Row reductions of the (B, p) arrays of the CG loop. For two variables (the GP fit) the reduction
# of a row is one elementwise operation on its two columns, in the same order, at a fraction of a
# reduction's setup cost: the same values bit for bit (a NaN may differ in its sign bit, which
# nothing reads; the CG's arrays hold no NaN there).
def _rmax(a: np.ndarray) -> np.ndarray:
    """``a.max(1)`` of a 2-D array."""
    return np.maximum(a[:, 0], a[:, 1]) if a.shape[1] == 2 else _row_max(a, 1)


def _rmin(a: np.ndarray) -> np.ndarray:
    """``a.min(1)`` of a 2-D array."""
    return np.minimum(a[:, 0], a[:, 1]) if a.shape[1] == 2 else _row_min(a, 1)


def _rany(a: np.ndarray) -> np.ndarray:
    """``a.any(1)`` of a 2-D bool array."""
    return a[:, 0] | a[:, 1] if a.shape[1] == 2 else _row_any(a, 1)


@dataclass(frozen=True, slots=True, kw_only=True)
class CGOptions:
    """Options of :func:`minimise_batch` (keyword-only, validated).

    Parameters
    ----------
    max_iter : int
        Maximum CG iterations per row (>= 0). Default 50.
    gtol : float
        Convergence when the infinity norm of the projected gradient is at most ``gtol`` (units
        of ``f`` per unit of ``x``). Default 1e-5.
    ftol : float
        Convergence when an iteration improves the objective by at most ``ftol * max(1, |f|)``.
        Default 1e-13.
    max_line_search : int
        Maximum objective evaluations per line search (>= 1). Default 20.
    first_step : float
        Inverse curvature guess of the very first line search (units of ``x^2`` per unit of
        ``f``): its first trial is ``x0 - first_step * g`` (later ones use the Barzilai-Borwein
        curvature of the previous step). Every first trial changes no variable by more than 1,
        so scale the variables for 1 to be a long step (log-parameters, say). Default 0.1 (the
        GP's LOO objective has a curvature of ~10-100 in log gamma).
    """

    max_iter: int = 50
    gtol: float = 1e-5
    ftol: float = 1e-13
    max_line_search: int = 20
    first_step: float = 0.1

    def __post_init__(self) -> None:
        for name, low in (("max_iter", 0), ("max_line_search", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
        for name in ("gtol", "ftol", "first_step"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite float >= 0, got {value!r}")
        if not self.first_step > 0:
            raise ValueError(f"first_step must be > 0, got {self.first_step!r}")


@dataclass(frozen=True, slots=True, eq=False)
class CGResult:
    """Result of :func:`minimise_batch`, one row per problem.

    Attributes
    ----------
    x : ndarray, shape (B, p)
        Best point per row (``x0`` for :attr:`CGStatus.NOT_FINITE` rows).
    f : ndarray, shape (B,)
        Objective at ``x`` (``+inf`` where it is not finite).
    status : ndarray of int8, shape (B,)
        :class:`CGStatus` codes.
    iterations : ndarray of int64, shape (B,)
        CG iterations (accepted steps) per row.
    evaluations : ndarray of int64, shape (B,)
        Objective evaluations per row, the one at ``x0`` included.
    """

    x: np.ndarray
    f: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    evaluations: np.ndarray


_DEFAULT_OPTIONS = CGOptions()


def minimise_batch(
    fun: Objective,
    x0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    *,
    options: CGOptions = _DEFAULT_OPTIONS,
    f0: np.ndarray | None = None,
    g0: np.ndarray | None = None,
) -> CGResult:
    """Minimise ``B`` independent objectives inside a box by projected Polak-Ribiere+ CG.

    Parameters
    ----------
    fun : Objective
        ``f, g = fun(x, rows)``: values (B,) and gradients (B, p) at the points ``x`` (B, p);
        see :data:`Objective`.
    x0 : ndarray, shape (B, p)
        Starting points, inside the box (clip them first).
    lower, upper : ndarray, shape (p,)
        Box bounds, ``lower <= upper`` (finite).
    options : CGOptions, optional
        Tolerances and limits (default ``CGOptions()``).
    f0, g0 : ndarray, optional
        ``fun(x0, None)`` when the caller has it already (both or neither); it is counted as
        one evaluation either way.

    Returns
    -------
    CGResult
        Fresh arrays (nothing shares memory with the arguments).

    Raises
    ------
    ValueError
        On inconsistent shapes.
    """
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 2 or np.shape(lower) != x0.shape[1:] or np.shape(upper) != x0.shape[1:]:
        raise ValueError(
            f"x0 must have shape (B, p) and lower, upper shape (p,), got {x0.shape}, "
            f"{np.shape(lower)}, {np.shape(upper)}"
        )
    if (f0 is None) != (g0 is None):
        raise ValueError("give both f0 and g0, or neither")
    if f0 is None or g0 is None:
        f0, g0 = fun(x0, None)
    bsize = x0.shape[0]
    # a start that is already optimal (e.g. a warm start at steady state) needs no CG
    act = ((x0 <= lower + _BOUND_TOL) & (g0 > 0)) | ((x0 >= upper - _BOUND_TOL) & (g0 < 0))
    done = _rmax(np.abs(np.where(act, 0.0, g0))) <= options.gtol
    if 0 not in (done & np.isfinite(f0)).tobytes():  # (all rows; see the note at the top)
        return CGResult(
            x=x0.copy(),
            f=f0.copy(),
            status=np.full(bsize, _CONVERGED, dtype=np.int8),
            iterations=np.zeros(bsize, dtype=np.int64),
            evaluations=np.ones(bsize, dtype=np.int64),
        )
    cg = _CG(fun, lower, upper, x0, options, f0, g0)
    with np.errstate(all="ignore"):
        cg.run()
    return CGResult(x=cg.x, f=cg.f, status=cg.status, iterations=cg.iters, evaluations=cg.nevals)


def _max_step(x: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Largest step along ``d`` that keeps ``x`` inside the box, per row."""
    room = (np.where(d > 0, hi, lo) - x) / d  # (called under np.errstate(all="ignore"))
    return np.maximum(_rmin(np.where(d != 0, room, np.inf)), 0.0)


def _div(a: float, b: float) -> float:
    """``a / b`` of Python floats as numpy divides float64: +-inf or nan for a zero divisor."""
    if b == 0.0:
        if a != a or a == 0.0:
            return math.nan
        return math.inf if (a > 0.0) == (math.copysign(1.0, b) > 0.0) else -math.inf
    return a / b


def _dot2(a: float, b: float) -> float:
    """``np.array([[a, b]]) @ np.ones(2)`` of Python floats: ``a + b``, a zero as +0 (BLAS's)."""
    return (a + b) + 0.0


def _step_in_box(x: float, a: float, d: float, lo: float, hi: float) -> float:
    """``x + a d`` clipped into ``[lo, hi]`` in Python floats, as the batch form's
    ``np.minimum(np.maximum(x + a d, lo), hi)`` (a NaN stays NaN)."""
    t = x + a * d
    t = t if t > lo or t != t else lo
    return t if t < hi or t != t else hi


def _max_step2(
    x0: float, x1: float, d0: float, d1: float, lo0: float, lo1: float, hi0: float, hi1: float
) -> float:
    """:func:`_max_step` of one two-variable row in Python floats (the same operations)."""
    r0 = _div((hi0 if d0 > 0 else lo0) - x0, d0) if d0 != 0 else math.inf
    r1 = _div((hi1 if d1 > 0 else lo1) - x1, d1) if d1 != 0 else math.inf
    m = r0 if r0 < r1 or r0 != r0 else r1
    return m if m > 0.0 or m != m else 0.0


def _ls_step(
    at: float, ft: float, dpt: float, low: list[float], high: list[float], up: bool, amax: float
) -> tuple[float, bool]:
    """Next trial step of one row's line search after a trial that was not accepted.

    ``at, ft, dpt`` are the trial's step, value and directional derivative, ``low`` and ``high``
    the bracket ends ``(a, f, dphi)`` before the trial (``high`` is ``_NO_BRACKET`` before the
    first bracket), ``up`` whether the trial becomes the high end (else the low end), ``amax``
    the longest step inside the box. Returns the next trial step and whether the bracket has
    shrunk to nothing (give up). Extrapolation without a bracket: secant on the directional
    derivative; with one: the cubic through both ends (values and derivatives, Nocedal &
    Wright (3.59)), safeguarded inside the bracket (near the low end only on a first
    backtrack, where the trial was too long), bisection when the bracket shrinks slowly.

    The arithmetic is the batch form's, operation for operation on IEEE doubles (Python floats
    round exactly as float64 arrays do): ``np.maximum(a, b)`` is ``a if a > b or a != a else
    b`` (likewise ``np.minimum``), a division by zero gives what numpy gives (:func:`_div`),
    the square root of a negative number nan; so the steps are the vectorised ones bit for bit.
    """
    la, lf, ldp = low
    if dpt > ldp:
        ext = at - _div(dpt * (at - la), dpt - ldp)
        bound = 2.0 * at
        ext = ext if ext > bound or ext != ext else bound
        bound = 50.0 * at
        ext = ext if ext < bound or ext != ext else bound
    else:
        ext = 8.0 * at
    w_old = high[0] - la  # inf before the first bracket
    if up:
        a1, f1, d1 = la, lf, ldp
        a2, f2, d2 = at, ft, dpt
    else:
        a1, f1, d1 = at, ft, dpt
        a2, f2, d2 = high
    if not a2 < math.inf:  # no bracket yet
        return (ext if ext < amax or ext != ext else amax), False
    w = a2 - a1
    e1 = d1 + d2 - _div(3.0 * (f1 - f2), a1 - a2)
    disc = e1 * e1 - d1 * d2
    e2 = math.sqrt(disc) if disc >= 0.0 else math.nan
    itp = a2 - _div(w * (d2 + e2 - e1), d2 - d1 + 2.0 * e2)
    if not math.isfinite(itp):
        itp = a1 + 0.25 * w
    bound = a1 + (0.1 if a1 > 0 else 1e-3) * w
    itp = itp if itp > bound or itp != itp else bound
    bound = a2 - 0.1 * w
    itp = itp if itp < bound or itp != itp else bound
    if w > 0.66 * w_old:
        itp = a1 + 0.5 * w
    return itp, w <= 1e-12 * a2


class _CG:
    """Projected Polak-Ribiere+ conjugate gradient, vectorised over batch rows.

    Every row runs its own CG with its own line search: strong Wolfe conditions (Nocedal &
    Wright, Alg. 3.5/3.6) with a small slack on the sufficient-decrease test, so that steps at
    rounding level are judged by the (accurate) derivative as in Hager & Zhang's approximate Wolfe
    conditions; extrapolation by the secant of the directional derivative, interpolation by the
    cubic through both bracket ends, safeguarded, with bisection when the bracket shrinks slowly.
    The first trial step of each line search is the Newton step for the Barzilai-Borwein
    curvature of the previous iteration. The CG restarts (steepest descent) when the set of
    frozen variables changes, after a line search that ended without meeting the Wolfe
    conditions, and when the direction is not sufficiently downhill.

    The state machine is flattened: every round evaluates the objective once for every running
    row at that row's current trial point, whatever phase it is in, so a batch costs as many
    rounds as its slowest row needs evaluations; all state lives in full ``(B, ...)`` arrays
    updated under masks. Some steps run per row, in Python floats with the batch form's
    operations one for one: the bracket update and next trial step of the rows whose trial was
    not accepted (a few per round, :func:`_ls_step`), and, for two variables, the update after
    accepted steps and the new direction of at most ``_FEW_ROWS`` rows (:meth:`_accept_rows`,
    :meth:`_direction_rows`; 2.6x cheaper than the batch form for 5-9 rows), and whole rounds
    in which at most ``_FEW_RUN`` rows still run (:meth:`_round_rows`: the objective is then
    asked for those rows only); on batches of ~10 rows that is cheaper than some dozens of
    numpy calls on tiny arrays each.

    Bounds: a variable on a bound whose gradient points outwards is frozen (projected gradient)
    and the step is capped where the first free variable reaches its bound.
    """

    def __init__(
        self,
        fun: Objective,
        lower: np.ndarray,
        upper: np.ndarray,
        x0: np.ndarray,
        opts: CGOptions,
        f: np.ndarray,
        g: np.ndarray,
    ) -> None:
        self.fun = fun
        self.lower, self.upper = lower, upper
        self.opts = opts
        self.ones_p = np.ones(x0.shape[1])
        self.p2 = x0.shape[1] == 2  # few-row directions in Python floats (_direction_rows)
        self.lower_l, self.upper_l = (
            np.asarray(lower, float).tolist(),
            np.asarray(upper, float).tolist(),
        )
        self.lo_tol = lower + _BOUND_TOL  # a variable this close to a bound is on it
        self.hi_tol = upper - _BOUND_TOL
        self.lo_tol_l, self.hi_tol_l = self.lo_tol.tolist(), self.hi_tol.tolist()
        bsize, p = x0.shape
        self.x = x0.copy()
        self.f, self.g = f.copy(), g.copy()
        self.nevals = np.ones(bsize, dtype=np.int64)
        self.iters = np.zeros(bsize, dtype=np.int64)
        self.running = np.isfinite(f)
        self.status = np.where(self.running, _MAX_ITER, _NOT_FINITE).astype(np.int8)
        # the internal state in a few blocks (allocations cost more than their few elements),
        # each array a separate contiguous row of its block:
        # search direction, projected gradient, the CG memory of them, the low end's gradient
        self.d, self.pg, self.d_prev, self.pg_prev, self.lo_g = np.zeros((5, bsize, p))
        # frozen set and its CG memory
        self.act, self.act_prev = np.zeros((2, bsize, p), dtype=bool)
        # directional derivative at 0, longest step, a trial this long is on the bound,
        # inverse curvature, the Armijo slack, trial step
        vec = np.empty((6, bsize))
        vec[0] = -1.0
        vec[1:3] = np.inf
        vec[3] = float(opts.first_step)
        vec[4:] = 0.0
        self.dp0, self.amax, self.acap, self.bb, self.eps_f, self.a_t = vec
        self.force_sd, self.sd = np.ones((2, bsize), dtype=bool)
        # line search: bracket ends (a, f, dphi) as columns, and the trial count
        self.lo, self.hi = np.zeros((2, bsize, 3))
        self.ls_n = np.zeros(bsize, dtype=np.int64)

    def _direction(self, mask: np.ndarray) -> None:
        """Convergence test, new search direction and first trial step for the ``mask`` rows."""
        if self.p2 and np.count_nonzero(mask) <= _FEW_ROWS:
            self._direction_rows(mask.nonzero()[0].tolist())
            return
        opts, lo, hi = self.opts, self.lower, self.upper
        x, g = self.x, self.g
        act = ((x <= self.lo_tol) & (g > 0)) | ((x >= self.hi_tol) & (g < 0))
        pg = np.where(act, 0.0, g)
        conv = mask & (_rmax(np.abs(pg)) <= opts.gtol)
        done = conv | (mask & (self.iters >= opts.max_iter))
        if 1 in done.tobytes():
            self.status[conv] = _CONVERGED  # the others keep MAX_ITER
            self.running &= ~done
            mask = mask ^ done  # (done is a subset of mask)
            if 1 not in mask.tobytes():
                return
        ones = self.ones_p
        pgp = self.pg_prev
        den = (pgp * pgp) @ ones
        pg2 = (pg * pg) @ ones
        num = pg2 - (pg * pgp) @ ones
        rst = self.force_sd | _rany(act != self.act_prev) | ~(den > 0)
        beta = np.where(rst, 0.0, np.maximum(num, 0.0) / den)  # Polak-Ribiere+
        # (without a restart the frozen set is unchanged, and d_prev is 0 on it already)
        d = beta[:, None] * self.d_prev - pg
        dp0 = (d * pg) @ ones
        dd = (d * d) @ ones
        amax = _max_step(x, d, lo, hi)
        # not (sufficiently) downhill, or blocked by a bound: steepest descent instead
        poor = mask & ~((dp0 < 0) & (dp0 * dp0 >= 1e-6 * pg2 * dd) & (amax > 1e-12))
        if 1 in poor.tobytes():
            d = np.where(poor[:, None], -pg, d)
            dp0 = np.where(poor, -pg2, dp0)
            dd = np.where(poor, pg2, dd)
            amax = np.where(poor, _max_step(x, d, lo, hi), amax)
            rst = rst | poor
        # first trial: the Newton step along d for the Barzilai-Borwein curvature 1 / bb,
        # no variable changed by more than 1, inside the box
        a0 = np.minimum(np.minimum(self.bb * -dp0 / dd, 1.0 / _rmax(np.abs(d))), amax)
        m1 = mask[:, None]
        np.copyto(self.d, d, where=m1)
        np.copyto(self.pg, pg, where=m1)
        np.copyto(self.act, act, where=m1)
        np.copyto(self.dp0, dp0, where=mask)
        np.copyto(self.amax, amax, where=mask)
        np.copyto(self.acap, amax * (1.0 - 1e-12), where=mask)
        np.copyto(self.sd, rst, where=mask)
        np.copyto(self.a_t, a0, where=mask)
        np.copyto(self.eps_f, 1e-10 * (1.0 + np.abs(self.f)), where=mask)
        np.copyto(self.lo[:, 0], 0.0, where=mask)
        np.copyto(self.lo[:, 1], self.f, where=mask)
        np.copyto(self.lo[:, 2], dp0, where=mask)
        np.copyto(self.hi, _NO_BRACKET, where=m1)
        self.ls_n[mask] = 0

    def _direction_rows(self, rows: list[int]) -> None:
        """:meth:`_direction` for a few rows of a two-variable batch, in Python floats.

        The batch form's operations one for one (see :func:`_ls_step` for the float semantics;
        a two-term ``(u * v) @ ones`` is ``u0 * v0 + u1 * v1`` with a zero made +0, as BLAS
        returns it: :func:`_dot2`).
        """
        opts = self.opts
        gtol, max_iter = opts.gtol, opts.max_iter
        lo0, lo1 = self.lower_l
        hi0, hi1 = self.upper_l
        lt0, lt1 = self.lo_tol_l
        ht0, ht1 = self.hi_tol_l
        x_l, g_l, f_l = self.x.tolist(), self.g.tolist(), self.f.tolist()
        pgp_l, dpv_l, actp_l = self.pg_prev.tolist(), self.d_prev.tolist(), self.act_prev.tolist()
        fsd_l, it_l, bb_l = self.force_sd.tolist(), self.iters.tolist(), self.bb.tolist()
        inf = math.inf
        for r in rows:
            x0, x1 = x_l[r]
            g0, g1 = g_l[r]
            act0 = (x0 <= lt0 and g0 > 0) or (x0 >= ht0 and g0 < 0)
            act1 = (x1 <= lt1 and g1 > 0) or (x1 >= ht1 and g1 < 0)
            pg0 = 0.0 if act0 else g0
            pg1 = 0.0 if act1 else g1
            u, v = abs(pg0), abs(pg1)
            conv = (u if u > v or u != u else v) <= gtol
            if conv or it_l[r] >= max_iter:
                if conv:
                    self.status[r] = _CONVERGED  # the others keep MAX_ITER
                self.running[r] = False
                continue
            p0, p1 = pgp_l[r]
            den = _dot2(p0 * p0, p1 * p1)
            pg2 = _dot2(pg0 * pg0, pg1 * pg1)
            num = pg2 - _dot2(pg0 * p0, pg1 * p1)
            a_prev = actp_l[r]
            rst = fsd_l[r] or act0 != a_prev[0] or act1 != a_prev[1] or not den > 0
            if rst:
                beta = 0.0
            else:
                beta = (num if num > 0.0 or num != num else 0.0) / den  # (den > 0)
            dv0, dv1 = dpv_l[r]
            d0 = beta * dv0 - pg0
            d1 = beta * dv1 - pg1
            dp0 = _dot2(d0 * pg0, d1 * pg1)
            dd = _dot2(d0 * d0, d1 * d1)
            amax = _max_step2(x0, x1, d0, d1, lo0, lo1, hi0, hi1)
            if not (dp0 < 0 and dp0 * dp0 >= 1e-6 * pg2 * dd and amax > 1e-12):  # poor
                d0, d1 = -pg0, -pg1
                dp0, dd = -pg2, pg2
                amax = _max_step2(x0, x1, d0, d1, lo0, lo1, hi0, hi1)
                rst = True
            u = _div(bb_l[r] * -dp0, dd)
            v0, v1 = abs(d0), abs(d1)
            v = _div(1.0, v0 if v0 > v1 or v0 != v0 else v1)
            a0 = u if u < v or u != u else v
            a0 = a0 if a0 < amax or a0 != a0 else amax
            f = f_l[r]
            self.d[r] = (d0, d1)
            self.pg[r] = (pg0, pg1)
            self.act[r] = (act0, act1)
            self.dp0[r] = dp0
            self.amax[r] = amax
            self.acap[r] = amax * (1.0 - 1e-12)
            self.sd[r] = rst
            self.a_t[r] = a0
            self.eps_f[r] = 1e-10 * (1.0 + abs(f))
            self.lo[r] = (0.0, f, dp0)
            self.hi[r] = (inf, math.nan, math.nan)
            self.ls_n[r] = 0

    def _accept_rows(
        self,
        rows: list[int],
        moved: np.ndarray,
        x_new: np.ndarray,
        f_new: np.ndarray,
        g_new: np.ndarray,
        acc: np.ndarray,
    ) -> np.ndarray:
        """The accepted steps of a few rows of a two-variable batch, in Python floats.

        :meth:`run`'s batch form of the step's update (Barzilai-Borwein curvature, the ``ftol``
        test, the CG memory) operation for operation; returns ``moved`` without the rows that
        converged by the ``ftol`` test.
        """
        x, f, g = self.x, self.f, self.g
        xo_l, fo_l, go_l = x.tolist(), f.tolist(), g.tolist()
        xn_l, fn_l, gn_l = x_new.tolist(), f_new.tolist(), g_new.tolist()
        acc_l = acc.tolist()
        flat = []
        for r in rows:
            if self._accept_row(r, *xo_l[r], fo_l[r], *go_l[r], *xn_l[r], fn_l[r], *gn_l[r],
                                acc_l[r]):  # fmt: skip
                flat.append(r)
        if flat:
            self.status[flat] = _CONVERGED
            self.running[flat] = False
            moved = moved.copy()
            moved[flat] = False
        return moved

    def _accept_row(
        self,
        r: int,
        xo0: float,
        xo1: float,
        fo: float,
        go0: float,
        go1: float,
        xn0: float,
        xn1: float,
        fn: float,
        gn0: float,
        gn1: float,
        wolfe: bool,
    ) -> bool:
        """The accepted step of row ``r`` (two variables) from ``xo, fo, go`` to ``xn, fn, gn``.

        Updates the row's point, value, gradient, Barzilai-Borwein curvature, iteration count
        and CG memory; returns whether it converged by the ``ftol`` test (the caller marks it).
        """
        s0, s1 = xn0 - xo0, xn1 - xo1
        sy = _dot2(s0 * (gn0 - go0), s1 * (gn1 - go1))
        if sy > 0:
            bb = _dot2(s0 * s0, s1 * s1) / sy
            bb = bb if bb > 1e-6 or bb != bb else 1e-6
            self.bb[r] = bb if bb < 1e3 or bb != bb else 1e3
        u = abs(fn)
        self.x[r] = (xn0, xn1)
        self.f[r] = fn
        self.g[r] = (gn0, gn1)
        self.iters[r] += 1
        self.d_prev[r] = self.d[r]
        self.pg_prev[r] = self.pg[r]
        self.act_prev[r] = self.act[r]
        self.force_sd[r] = not wolfe  # not a Wolfe step: restart
        return fo - fn <= self.opts.ftol * (1.0 if 1.0 > u else u)

    def _bracket(self, r: int, a: float, f_t: float, dpt: float, up: bool, g_t: np.ndarray,
                 a_new: float) -> None:
        """Row ``r``'s line-search bracket after the trial step ``a`` (objective ``f_t``,
        directional derivative ``dpt``, gradient ``g_t``): the trial becomes the high end
        (``up``) or the low end (with its gradient); ``a_new`` is the next trial step."""
        if up:
            self.hi[r] = (a, f_t, dpt)
        else:
            self.lo[r] = (a, f_t, dpt)
            self.lo_g[r] = g_t
        self.a_t[r] = a_new

    def _round_rows(self, rows: list[int]) -> None:
        """One round of :meth:`run` when only the ``rows`` run (at most ``_FEW_RUN``, p = 2).

        The batch round's operations for these rows one for one, in Python floats (see
        :func:`_ls_step` for the float semantics): the trial point, one objective call (for the
        ``running`` rows only), the Wolfe tests, the line-search step of a pending row, the
        accepted step (:meth:`_accept_row`), a failed line search and the new directions
        (:meth:`_direction_rows`). Rows are independent, so taking them one by one changes
        nothing.
        """
        run = self.running
        x, d, a_t = self.x, self.d, self.a_t
        lo0, lo1 = self.lower_l
        hi0, hi1 = self.upper_l
        xt = x.copy()  # (the rows that do not run keep their points: the callback ignores them)
        trial = []
        for r in rows:
            xo0, xo1 = x[r].tolist()
            d0, d1 = d[r].tolist()
            a = a_t.item(r)
            t0 = _step_in_box(xo0, a, d0, lo0, hi0)
            t1 = _step_in_box(xo1, a, d1, lo1, hi1)
            xt[r] = (t0, t1)
            trial.append((r, xo0, xo1, d0, d1, a, t0, t1))
        ft, gt = self.fun(xt, run)
        self.nevals += run
        self.ls_n += 1
        newdir = []
        max_ls, lo, hi, lo_g = self.opts.max_line_search, self.lo, self.hi, self.lo_g
        for r, xo0, xo1, d0, d1, a, t0, t1 in trial:
            f_t = ft.item(r)
            gt0, gt1 = gt[r].tolist()
            dpt = _dot2(gt0 * d0, gt1 * d1)
            dp0 = self.dp0.item(r)
            fo = self.f.item(r)
            armijo = f_t <= fo + _C1 * a * dp0 + self.eps_f.item(r)  # False for inf
            if armijo and (abs(dpt) <= -_C2 * dp0 or (dpt < 0 and a >= self.acap.item(r))):
                xn0, xn1, fn, gn0, gn1, wolfe = t0, t1, f_t, gt0, gt1, True
            else:
                up = not armijo or dpt > 0.0
                a_new, give = _ls_step(a, f_t, dpt, lo[r].tolist(), hi[r].tolist(), up,
                                       self.amax.item(r))  # fmt: skip
                self._bracket(r, a, f_t, dpt, up, gt[r], a_new)
                if not (give or self.ls_n.item(r) >= max_ls):
                    continue
                a1, fn, _ = lo[r].tolist()
                if not a1 > 0:  # the line search failed
                    sd = self.sd.item(r)
                    if sd:  # even steepest descent finds no measurable decrease
                        self.status[r] = _STALLED
                        run[r] = False
                    self.force_sd[r] = True
                    if not sd:
                        newdir.append(r)
                    continue
                # the best point found, the low end
                xn0 = _step_in_box(xo0, a1, d0, lo0, hi0)
                xn1 = _step_in_box(xo1, a1, d1, lo1, hi1)
                gn0, gn1 = lo_g[r].tolist()
                wolfe = False
            go0, go1 = self.g[r].tolist()
            if self._accept_row(r, xo0, xo1, fo, go0, go1, xn0, xn1, fn, gn0, gn1, wolfe):
                self.status[r] = _CONVERGED
                run[r] = False
            else:
                newdir.append(r)
        if newdir:
            self._direction_rows(newdir)

    def run(self) -> None:
        opts, fun = self.opts, self.fun
        lo_b, hi_b = self.lower, self.upper
        self._direction(self.running.copy())
        max_rounds = (opts.max_iter + 2) * (opts.max_line_search + 1)
        x, d, lo, hi = self.x, self.d, self.lo, self.hi
        p2 = self.p2
        for _ in range(max_rounds):
            run = self.running
            if p2:
                rows = run.nonzero()[0]
                if rows.size <= _FEW_RUN:
                    if not rows.size:
                        break
                    self._round_rows(rows.tolist())
                    continue
            elif 1 not in run.tobytes():
                break
            a_t, dp0, f0 = self.a_t, self.dp0, self.f
            xt = np.minimum(np.maximum(x + a_t[:, None] * d, lo_b), hi_b)
            ft, gt = fun(xt, run)
            self.nevals += run
            self.ls_n += 1
            dpt = (gt * d) @ self.ones_p
            armijo = ft <= f0 + _C1 * a_t * dp0 + self.eps_f  # False for inf
            acc = run & armijo & ((np.abs(dpt) <= -_C2 * dp0) | ((dpt < 0) & (a_t >= self.acap)))
            pend = run ^ acc  # (acc is a subset of run)
            giveup = None
            if 1 in pend.tobytes():
                # the bracket update and the next trial step of each pending row (a few per
                # round) in Python floats: see _ls_step
                max_ls = opts.max_line_search
                a_l, ft_l, dpt_l, arm_l = a_t.tolist(), ft.tolist(), dpt.tolist(), armijo.tolist()
                lo_l, hi_l = lo.tolist(), hi.tolist()
                amax_l, ls_l = self.amax.tolist(), self.ls_n.tolist()
                gv = None
                for r in pend.nonzero()[0].tolist():
                    at, f_t, dp = a_l[r], ft_l[r], dpt_l[r]
                    # the trial becomes the high end, or (sufficient decrease, still
                    # descending) the new low end
                    up = not arm_l[r] or dp > 0.0
                    a_new, give = _ls_step(at, f_t, dp, lo_l[r], hi_l[r], up, amax_l[r])
                    self._bracket(r, at, f_t, dp, up, gt[r], a_new)
                    if give or ls_l[r] >= max_ls:
                        if gv is None:
                            gv = np.zeros(a_t.shape[0], dtype=bool)
                        gv[r] = True
                giveup = gv
            if giveup is None:
                if 1 not in acc.tobytes():
                    continue
                moved, fail, newdir = acc, None, None
                x_new, f_new, g_new = xt, ft, gt
            else:
                a1, f1 = lo[:, 0], lo[:, 1]
                take_lo = giveup & (a1 > 0)
                moved = acc | take_lo
                fail = giveup & ~take_lo
                newdir = fail & ~self.sd
                x_lo = np.minimum(np.maximum(x + a1[:, None] * d, lo_b), hi_b)
                x_new = np.where(acc[:, None], xt, x_lo)
                f_new = np.where(acc, ft, f1)
                g_new = np.where(acc[:, None], gt, self.lo_g)
            n_moved = np.count_nonzero(moved)
            if n_moved and self.p2 and n_moved <= _FEW_ROWS:
                moved = self._accept_rows(moved.nonzero()[0].tolist(), moved, x_new, f_new,
                                          g_new, acc)  # fmt: skip
                newdir = moved if newdir is None else newdir | moved
            elif n_moved:
                m1 = moved[:, None]
                s_x = x_new - x
                sy = (s_x * (g_new - self.g)) @ self.ones_p
                bb = np.minimum(np.maximum((s_x * s_x) @ self.ones_p / sy, 1e-6), 1e3)
                np.copyto(self.bb, bb, where=moved & (sy > 0))
                flat = moved & (f0 - f_new <= opts.ftol * np.maximum(1.0, np.abs(f_new)))
                np.copyto(x, x_new, where=m1)
                np.copyto(self.f, f_new, where=moved)
                np.copyto(self.g, g_new, where=m1)
                self.iters += moved
                np.copyto(self.d_prev, d, where=m1)
                np.copyto(self.pg_prev, self.pg, where=m1)
                np.copyto(self.act_prev, self.act, where=m1)
                np.copyto(self.force_sd, ~acc, where=moved)  # not a Wolfe step: restart
                if 1 in flat.tobytes():
                    self.status[flat] = _CONVERGED
                    self.running &= ~flat
                    moved = moved & ~flat
                newdir = moved if newdir is None else newdir | moved
            if fail is not None and 1 in fail.tobytes():
                stalled = fail & self.sd  # even steepest descent finds no measurable decrease
                self.status[stalled] = _STALLED
                self.running &= ~stalled
                self.force_sd |= fail
            if newdir is not None and 1 in newdir.tobytes():
                self._direction(newdir)
