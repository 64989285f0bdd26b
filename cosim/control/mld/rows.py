"""The follower's constraint rows and the internal node problem they make up.

Rows ``lo <= L [u; e] + s_coef s + sv_coef s_v (+ delta terms) + Lt theta <= hi``, by block:

==============  ======  ===================================================================
block           steps   row
==============  ======  ===================================================================
``accel``       1..N    a_min <= a(k) <= a_max
``speed_lo``    1..N    v(k) + s_v >= 0 (soft)
``speed_hi``    1..N    v(k) - s_v <= v_max (soft)
``gap``         1..N    d(k) + s >= 0 (soft; with a reference predecessor)
``mode_e_lo``   1..N-1  g(k) >= -M delta_e(k) side of the EB mode (big-M written per tick)
``mode_e_hi``   1..N-1  g(k) <= M (1 - delta_e(k)) side
``mode_v_hi``   1..N-1  v(k) <= thr + M delta_v(k) (the moving guard)
``mode_v_lo``   1..N-1  v(k) >= thr - M (1 - delta_v(k))
``eb``          0..N-1  u(k) <= u_min + D_k (2 - delta_e(k) - delta_v(k)): EB means u_min
``comfort_hi``  0..N-1  u(k) - u(k-1) <= t_s u_max (relaxed by delta_e, per tick)
``comfort_lo``  0..N-1  u(k) - u(k-1) >= t_s u_min (relaxed by delta_e, per tick)
``eb_hold``     0..N-1  u(k) <= M_k (1 - delta_e(k)): EB never accelerates (only with
                        ``eb_hold_below_guard``; big-M written per tick)
``terminal``    N       d(N) + v_p(N)^2 / (2 b_p) - [secant of the ego's stopping distance]
                        + s >= margin (only with ``terminal_safety``; the secant's slope,
                        the u coefficients and the bound written per tick)
==============  ======  ===================================================================

With ``gap_constraint = "chance"`` the gap rows (and the terminal row) carry no events: their
bound is raised per tick by the chance set's worst position deficit instead.

The per-tick parts (big-M coefficients, row bounds, the e columns scaled by the forecast std,
the terminal row's u coefficients) are written by
:meth:`cosim.control.mld.FollowerMLD.update`; :func:`node_problem` preallocates the internal
problem with its static parts (the u, slack and mode columns, the chance row, the epigraphs of
the event costs, the slacks' and the events' costs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...solvers.problem import EventBlock, NodeProblem
from .layout import TH_UPREV, Layout, Lin
from .params import MLDParams

__all__ = ["ConstraintRows", "constraint_rows", "node_problem"]

_INF = math.inf


@dataclass(frozen=True, slots=True)
class ConstraintRows:
    """The core rows as matrices (see the module docstring).

    Parameters
    ----------
    L : ndarray, shape (m, N + G)
        Coefficients of ``[u; e]`` (e in unit std).
    Lt : ndarray, shape (m, n_theta)
        Coefficients of theta.
    lo, hi : ndarray, shape (m,)
        Static row bounds (infinite: no bound on that side).
    s_coef, sv_coef : ndarray, shape (m,)
        Coefficients of the slacks s and s_v.
    slices : dict of str to ndarray of int
        The rows of each block.
    """

    L: np.ndarray
    Lt: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    s_coef: np.ndarray
    sv_coef: np.ndarray
    slices: dict[str, np.ndarray]

    @property
    def m(self) -> int:
        """Number of rows."""
        return int(self.lo.shape[0])


def constraint_rows(lay: Layout, prm: MLDParams, ego: tuple[list[Lin], list[Lin], list[Lin]],
                    d_expr: list[Lin], g_expr: list[Lin], has_ref: bool) -> ConstraintRows:
    """Build the core rows.

    Parameters
    ----------
    lay : Layout
        The variables.
    prm : MLDParams
        Bounds and the guard threshold.
    ego : (x, v, a) lists of Lin
        The ego's states at k = 0..N.
    d_expr, g_expr : list of Lin
        The reference gap and its EB-mode expression at k = 0..N (unused without reference).
    has_ref : bool
        There is a reference predecessor (else the gap and EB-mode blocks are empty).
    """
    N, ts = lay.N, prm.step_s
    _, ev, ea = ego
    rows: list[Lin] = []
    lo: list[float] = []
    hi: list[float] = []
    ds_coef: list[float] = []
    dsv_coef: list[float] = []
    slices: dict[str, np.ndarray] = {}

    def add(e_: Lin, lo_: float, hi_: float, s_coef: float = 0.0,
            sv_coef: float = 0.0) -> int:
        rows.append(e_)
        lo.append(lo_)
        hi.append(hi_)
        ds_coef.append(s_coef)
        dsv_coef.append(sv_coef)
        return len(rows) - 1

    def block(kind: str, idx: list[int]) -> None:
        slices[kind] = np.array(idx, dtype=int)

    amin, amax = prm.accel_min_mps2, prm.accel_max_mps2
    umin, umax = prm.input_min_mps2, prm.input_max_mps2
    block("accel", [add(ea[k], amin, amax) for k in range(1, N + 1)])
    # both speed bounds are soft, with one slack s_v: v + s_v >= 0 and v - s_v <= v_max
    # (a hard v_max with the comfort bound is infeasible when accelerating close to it)
    block("speed_lo", [add(ev[k], 0.0, _INF, sv_coef=1.0) for k in range(1, N + 1)])
    block("speed_hi", [add(ev[k], -_INF, prm.speed_max_mps, sv_coef=-1.0)
                       for k in range(1, N + 1)])
    chance = prm.smpc.gap_constraint == "chance"

    def gap_row(k: int) -> Lin:
        """d(k); without its events under the chance-set reading (a per-tick bound instead)."""
        if not chance:
            return d_expr[k]
        d = d_expr[k].copy()
        d.ce[:] = 0.0
        return d

    if has_ref:
        block("gap", [add(gap_row(k), 0.0, _INF, 1.0) for k in range(1, N + 1)])
        block("mode_e_lo", [add(g_expr[k], 0.0, _INF) for k in range(1, N)])
        block("mode_e_hi", [add(g_expr[k], -_INF, 0.0) for k in range(1, N)])
    else:
        for kind in ("gap", "mode_e_lo", "mode_e_hi"):
            block(kind, [])
    vthr = prm.moving_speed_mps
    block("mode_v_hi", [add(ev[k], -_INF, vthr) for k in range(1, N)])
    block("mode_v_lo", [add(ev[k], vthr, _INF) for k in range(1, N)])
    eb_rows = []
    for k in range(N):
        e_ = lay.lin()
        e_.cu[k] = 1.0
        eb_rows.append(add(e_, -_INF, umin + 2.0 * (umax - umin)))
    block("eb", eb_rows)
    up, dn = [], []
    for k in range(N):
        e_ = lay.lin()
        e_.cu[k] = 1.0
        if k == 0:
            e_.ct[TH_UPREV] = -1.0
        else:
            e_.cu[k - 1] = -1.0
        up.append(add(e_, -_INF, ts * umax))
        dn.append(add(e_.copy(), ts * umin, _INF))
    block("comfort_hi", up)
    block("comfort_lo", dn)
    # the safety options' rows come last (the legacy rows keep their indices)
    if prm.smpc.eb_hold_below_guard:
        hold = []
        for k in range(N):
            e_ = lay.lin()
            e_.cu[k] = 1.0
            hold.append(add(e_, -_INF, umax))
        block("eb_hold", hold)
    else:
        block("eb_hold", [])
    if prm.smpc.terminal_safety and has_ref:
        # the static part is d(N); the stopping distance's secant is added per tick
        block("terminal", [add(gap_row(N), prm.smpc.terminal_margin_m, _INF, 1.0)])
    else:
        block("terminal", [])
    return ConstraintRows(L=np.array([np.r_[r.cu, r.ce] for r in rows]),
                          Lt=np.array([r.ct for r in rows]), lo=np.array(lo), hi=np.array(hi),
                          s_coef=np.array(ds_coef), sv_coef=np.array(dsv_coef), slices=slices)


def node_problem(lay: Layout, rows: ConstraintRows, prm: MLDParams, grid: np.ndarray,
                 neg_log_p: np.ndarray, budget: float,
                 slack_linear_weight: float | None = None) -> NodeProblem:
    """The internal node problem (core + epigraph t), preallocated with its static parts.

    ``slack_linear_weight`` is the slacks' linear weight in effect (default
    ``prm.smpc.slack_linear_weight``; the follower passes the derived one for ``-1``).

    Variables: the core ones, then ``t_k`` (k = 0..N-1), the epigraph of the cell cost
    ``-ln p`` of ``e_k``; rows: the core rows, the chance row ``sum_k t_k <= budget``, then
    per group the ``M - 1`` epigraph rows ``t_k >= `` each segment of the piecewise-linear
    interpolation of ``-ln p`` over the grid.
    """
    Gn, M = lay.N, grid.size
    nc = lay.n_core
    m_core = rows.m
    n_int = nc + Gn
    n_epi = Gn * (M - 1)
    m_int = m_core + 1 + n_epi
    i_chance = m_core
    it, ie = lay.it, lay.ie
    Pm = np.zeros((n_int, n_int), order="F")
    Gm = np.zeros((m_int, n_int), order="F")
    hl = np.full(m_int, -_INF)
    hu = np.full(m_int, _INF)
    lbv = np.zeros(n_int)
    ubv = np.zeros(n_int)
    cv = np.zeros(n_int)
    umin, umax = prm.input_min_mps2, prm.input_max_mps2
    # static parts of G: the u columns (but the terminal row's), the s and delta columns; the
    # e columns (scaled by the events' std) and the big-M coefficients are written per tick
    Gm[:m_core, lay.iu] = rows.L[:, :lay.N]
    Gm[:m_core, lay.i_s] = rows.s_coef
    Gm[:m_core, lay.i_sv] = rows.sv_coef
    eb = rows.slices["eb"]
    Gm[eb, lay.ide] = umax - umin
    Gm[eb, lay.idv] = umax - umin
    hold = rows.slices["eb_hold"]
    if hold.size:
        Gm[hold, lay.ide] = umax
    Gm[i_chance, it] = 1.0
    hu[i_chance] = budget
    slopes = np.diff(neg_log_p) / np.diff(grid)
    for k in range(Gn):
        for mseg in range(M - 1):
            r = m_core + 1 + k * (M - 1) + mseg
            Gm[r, it[k]] = 1.0
            Gm[r, ie[k]] = -slopes[mseg]
            hl[r] = neg_log_p[mseg] - slopes[mseg] * grid[mseg]
    cv[it] = prm.smpc.prob_weight
    rho = prm.smpc.slack_linear_weight if slack_linear_weight is None else slack_linear_weight
    Pm[lay.i_s, lay.i_s] = 2.0 * prm.smpc.slack_weight
    cv[lay.i_s] = rho
    Pm[lay.i_sv, lay.i_sv] = 2.0 * prm.smpc.slack_weight
    cv[lay.i_sv] = rho
    lbv[lay.iu], ubv[lay.iu] = umin, umax
    lbv[ie], ubv[ie] = grid[0], grid[-1]
    lbv[lay.i_s], ubv[lay.i_s] = 0.0, _INF
    lbv[lay.i_sv], ubv[lay.i_sv] = 0.0, _INF
    lbv[lay.ide], ubv[lay.ide] = 0.0, 1.0
    lbv[lay.idv], ubv[lay.idv] = 0.0, 1.0
    lbv[it], ubv[it] = float(neg_log_p.min()), float(neg_log_p.max())
    integer = np.r_[lay.ide, lay.idv]
    events = EventBlock(e_index=ie.copy(), t_index=it.copy(), grid=grid.copy(),
                        neg_log_p=neg_log_p.copy())
    return NodeProblem(P=Pm, c=cv, G=Gm, hl=hl, hu=hu, lb=lbv, ub=ubv, integer=integer,
                       events=events, clean_bounds=True)
