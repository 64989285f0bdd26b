"""The follower MIQP: built once per vehicle from its parts, written per tick.

:class:`FollowerMLD` composes the build-time parts (:mod:`.layout`, :mod:`.cost`, :mod:`.rows`,
:mod:`.presolve`) and owns the per-tick update, split by what it writes: the data vector theta
and the events' std, the cost, the events' columns of the constraint matrix, the events'
bounds, the presolve (the interval fixed point), the mode rows, the safety options' rows (the
chance-set gap bound, the terminal safe-stopping row), the soft rows, the EB and comfort rows
(and the EB hold rows). The row writers share one :class:`_Tick`: the tick's state, the
variables' bounds and the values they compute, written into the problem at the end of the
update (each array at once, through the positions of :class:`_Entries`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...solvers.miqp import MIQP
from ...vehicle import euler_condensed
from ..base import Belief
from .cost import cost_residuals
from .layout import TH_A0, TH_UPREV, TH_V0, TH_XP0, Layout, belief_states, ego_states, reference_gap
from .params import MLDParams, TickData, event_grid
from .presolve import (
    MODE_MARGIN,
    IntervalModel,
    PresolveBounds,
    predecessor_maps,
    presolve_iterated,
    presolve_sweep,
)
from .rows import constraint_rows, node_problem
from .safety import ChanceBound, derived_slack_linear_weight, safe_stop_cap, stop_secant

__all__ = ["FollowerMLD"]

_INF = math.inf

_HL_BLOCKS = ("mode_v_lo", "mode_e_lo", "gap", "terminal", "speed_lo")
"""The row blocks whose lower bounds the writers compute per tick (every other row's lower
bound is its static bound minus its theta terms)."""

_HU_BLOCKS = ("mode_v_hi", "mode_e_hi", "speed_hi", "eb", "eb_hold")
"""The row blocks whose upper bounds the writers compute per tick."""

_G_WRITERS = ("guard", "eb_mode", "eb_comfort", "eb_hold", "terminal")
"""The writers of per-tick coefficients of the constraint matrix (see :class:`_Entries`)."""


@dataclass(slots=True)
class _Tick:
    """One update's working data: the tick's state, the variables' bounds and the values the
    row writers compute (Python floats: the writers' loops have length N, where numpy's
    per-call overhead costs more than the arithmetic; written into the problem at the end of
    the update).

    Parameters
    ----------
    v_mps, a_mps2, u_prev_mps2 : float
        The ego's speed, acceleration and last input.
    presolve : bool
        Fix the modes the bounds decide and drop the rows they imply.
    ref_active : bool
        The reference predecessor's terms are in the problem.
    sigma : list of float, length G
        The events' std (zero with the events off).
    lt : list of float, length m_core
        The core rows' theta terms ``Lt theta``.
    xp_mean : list of float, length N - 1
        The reference predecessor's mean position minus the constant of g(k), k = 1..N-1.
    d_mean : list of float, length N
        The same minus the constant of the gap d(k), k = 1..N.
    w0 : float
        The terminal row's w = v(N) + (a(N) + b) / f without the inputs and b / f.
    lb, ub : list of float
        The variables' bounds.
    spread : list of float, length N
        The reference predecessor's largest position deviation over the events, k = 1..N
        (zero with the events off).
    dv0, de0 : int
        The modes at k = 0 (the moving guard, the EB mode).
    u_lo, u_hi : list of float, length N
        The presolved input bounds (with the safe-stopping cap on u(0)).
    hl, hu : dict of str to list of float
        The row bounds the writers compute, by block (:data:`_HL_BLOCKS`, :data:`_HU_BLOCKS`),
        in the block's row order.
    g : dict of str to list of float
        The per-tick coefficients of G, by writer (:data:`_G_WRITERS`), in the order of
        :class:`_Entries`.
    """

    v_mps: float
    a_mps2: float
    u_prev_mps2: float
    presolve: bool
    ref_active: bool
    sigma: list[float]
    lt: list[float]
    xp_mean: list[float]
    d_mean: list[float]
    w0: float
    lb: list[float]
    ub: list[float]
    spread: list[float]
    dv0: int = 0
    de0: int = 0
    u_lo: list[float] = field(default_factory=list)
    u_hi: list[float] = field(default_factory=list)
    hl: dict[str, list[float]] = field(default_factory=dict)
    hu: dict[str, list[float]] = field(default_factory=dict)
    g: dict[str, list[float]] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class _Entries:
    """Where the values the row writers compute go (the rest of the rows' data is static, or
    the static bound minus the rows' theta terms, written by numpy at once).

    Parameters
    ----------
    g : ndarray of int
        Positions in the column-major flat view of G (``qp.G.ravel(order="F")``) of the
        per-tick coefficients, by writer in the order of ``g_writers``, each writer's in the
        order it lists them (row k of a block at its k-th column): ``guard``, the moving
        guard's rows ``mode_v_hi``, then ``mode_v_lo``, at delta_v(1..N-1); ``eb_mode``, the
        EB mode's rows ``mode_e_lo``, then ``mode_e_hi``, at delta_e(1..N-1); ``eb_comfort``,
        the ``eb`` rows at delta_e(0..N-1), then at delta_v(0..N-1), the ``comfort_hi``, then
        the ``comfort_lo`` rows at delta_e(0..N-1); ``eb_hold``, the ``eb_hold`` rows at
        delta_e(0..N-1); ``terminal``, the ``terminal`` row at u(0..N-1).
    g_writers : tuple of str
        The writers of :data:`_G_WRITERS` with entries in this problem.
    hl, hu : ndarray of int
        The rows whose lower (upper) bounds the writers compute: the blocks of ``hl_blocks``
        (``hu_blocks``) in that order.
    hl_blocks, hu_blocks : tuple of str
        The blocks of :data:`_HL_BLOCKS` (:data:`_HU_BLOCKS`) with rows in this problem.
    """

    g: np.ndarray
    g_writers: tuple[str, ...]
    hl: np.ndarray
    hl_blocks: tuple[str, ...]
    hu: np.ndarray
    hu_blocks: tuple[str, ...]

    @classmethod
    def create(cls, rows: dict[str, np.ndarray], lay: Layout, n_rows: int) -> _Entries:
        """The positions for the row blocks ``rows`` of a matrix of ``n_rows`` rows."""

        def at(*blocks: tuple[str, np.ndarray]) -> np.ndarray:
            return np.concatenate([cols * n_rows + rows[kind] if rows[kind].size
                                   else rows[kind] for kind, cols in blocks])

        de, dv = lay.ide, lay.idv
        g = {"guard": at(("mode_v_hi", dv[1:]), ("mode_v_lo", dv[1:])),
             "eb_mode": at(("mode_e_lo", de[1:]), ("mode_e_hi", de[1:])),
             "eb_comfort": at(("eb", de), ("eb", dv), ("comfort_hi", de), ("comfort_lo", de)),
             "eb_hold": at(("eb_hold", de)),
             "terminal": at(("terminal", lay.iu))}
        g_writers = tuple(w for w in _G_WRITERS if g[w].size)
        hl_blocks = tuple(kind for kind in _HL_BLOCKS if rows[kind].size)
        hu_blocks = tuple(kind for kind in _HU_BLOCKS if rows[kind].size)

        def joined(parts: list[np.ndarray]) -> np.ndarray:
            return np.concatenate(parts) if parts else np.zeros(0, dtype=int)

        return cls(g=joined([g[w] for w in g_writers]), g_writers=g_writers,
                   hl=joined([rows[kind] for kind in hl_blocks]), hl_blocks=hl_blocks,
                   hu=joined([rows[kind] for kind in hu_blocks]), hu_blocks=hu_blocks)


@dataclass(frozen=True, slots=True)
class _ThetaTerms:
    """The tick's affine functions of theta stacked into one matrix (one product per tick).

    Parameters
    ----------
    matrix : ndarray, shape (n, n_theta)
        The maps, in the order below.
    rows : slice
        The core rows' terms ``Lt theta``.
    xp_mean : slice
        The reference predecessor's mean position minus the constant of g(k), k = 1..N-1
        (the presolve's bounds of g).
    d_mean : slice
        The same minus the constant of the gap d(k), k = 1..N (the soft gap rows).
    g0 : int
        The EB-mode expression g(0) (the mode at k = 0; zero without a reference).
    w0 : int
        The terminal row's w = v(N) + (a(N) + b) / f without the inputs and b / f (zero
        without the terminal row).
    residuals : slice
        The cost's residuals at u = 0, e = 0 (``Rt theta``); last: the terms before it are
        read as Python floats.
    """

    matrix: np.ndarray
    rows: slice
    xp_mean: slice
    d_mean: slice
    g0: int
    w0: int
    residuals: slice

    @classmethod
    def stack(cls, rows: np.ndarray, xp_mean: np.ndarray, d_mean: np.ndarray,
              g0: np.ndarray, w0: np.ndarray, residuals: np.ndarray) -> _ThetaTerms:
        """Stack the maps (matrices of n_theta columns; ``g0``, ``w0``: vectors)."""
        blocks = (rows, xp_mean, d_mean, g0[None, :], w0[None, :], residuals)
        ends = np.cumsum([b.shape[0] for b in blocks]).tolist()
        s = [slice(start, end) for start, end in zip([0] + ends[:-1], ends, strict=True)]
        return cls(matrix=np.vstack(blocks), rows=s[0], xp_mean=s[1], d_mean=s[2],
                   g0=s[3].start, w0=s[4].start, residuals=s[5])


def _box_range(coef: list[float], lo: list[float], hi: list[float],
               const: float) -> tuple[float, float]:
    """The range of ``const + coef . u`` over the box ``lo <= u <= hi``."""
    low = high = const
    for c, lo_k, hi_k in zip(coef, lo, hi, strict=True):
        if c >= 0.0:
            low += c * lo_k
            high += c * hi_k
        else:
            low += c * hi_k
            high += c * lo_k
    return low, high


def _as_slice(index: np.ndarray) -> slice:
    """The slice of a contiguous ascending index range."""
    out = slice(int(index[0]), int(index[-1]) + 1)
    assert np.array_equal(np.arange(out.start, out.stop), index)
    return out


class FollowerMLD:
    """One follower's MIQP, built once, updated per tick.

    Parameters
    ----------
    vehicle : int
        The ego's id n (>= 1).
    in_neighbors : tuple of int
        Sorted ids of the vehicles whose beliefs the ego receives (may include vehicles behind
        it in bidirectional graphs).
    params : MLDParams
        The parameters.

    Notes
    -----
    The *reference predecessor* (used for Delta d, Delta v, the modes, the events and the soft
    gap) is the nearest heard predecessor ``p = max{i in in_neighbors, i < n}``; the
    ``n - 1 - p`` unheard vehicles between it and the ego are assumed at their desired spacing
    at the ego's speed: the immediate predecessor's position is estimated as
    ``x_p - (n - 1 - p) (tau v_n + d_s + l_v)`` and its speed as ``v_p``. Without any heard
    predecessor those terms are absent (modes fixed to 0, events off).
    """

    def __init__(self, vehicle: int, in_neighbors: tuple[int, ...], params: MLDParams):
        self.vehicle = int(vehicle)
        self.in_neighbors = tuple(sorted(int(i) for i in in_neighbors))
        if self.vehicle in self.in_neighbors:
            raise ValueError("a vehicle cannot be its own in-neighbour")
        self.params = prm = params
        N = self.N = prm.horizon_steps
        preds = [i for i in self.in_neighbors if i < self.vehicle]
        self.ref = max(preds) if preds else None
        self.n_unheard = (self.vehicle - 1 - self.ref) if self.ref is not None else 0
        self.others = tuple(i for i in self.in_neighbors if i != self.ref)
        sm = prm.smpc
        self.grid, self.neg_log_p = event_grid(sm.event_grid_points, sm.event_grid_span_sigma)
        self.M = self.grid.size
        self.G = Gn = N  # event groups at k = 0..N-1
        self.budget = -N * math.log(sm.chance_level_per_step)
        # the slacks' linear weight in effect: explicit, or derived (-1) for this vehicle
        self.slack_linear_weight = (
            sm.slack_linear_weight if sm.slack_linear_weight >= 0.0
            else derived_slack_linear_weight(prm, self.vehicle, self.in_neighbors))
        self._layout_variables(Layout.create(N, self.others))

        # ---- the ego (condensed forward-Euler model) and the beliefs as expressions ---------
        self._S0, self._Su = euler_condensed(prm.step_s, prm.driveline_bandwidth_per_s, N)
        lay = self.layout
        ego = ego_states(lay, self._S0, self._Su)
        xb, vb = belief_states(lay, self.ref, self.others, prm.step_s)
        self._d_expr, self._g_expr = (
            reference_gap(prm, self.n_unheard, xb[self.ref], ego[0], ego[1])
            if self.ref is not None else ([], []))

        # ---- cost residuals: sum_r w_r (R [u; e] + Rt theta)^2 ------------------------------
        cost = cost_residuals(lay, prm, self.vehicle, self.in_neighbors, self.ref, ego, xb, vb,
                              self._g_expr)
        self._R, self._Rt, self._w_base = cost.R, cost.Rt, cost.weights
        self._R2T = np.ascontiguousarray(2.0 * cost.R.T)  # c's u/e part is R2T (w r0), scaled
        # whose belief each residual needs, as a position in the tick's "heard" vector
        # [always, the reference predecessor, the other in-neighbours in order], and the
        # Hessian of each one's residuals (P's u/e block with unit events: their sum over
        # the beliefs heard)
        owner = {-1: 0, -2: 1, **{i: 2 + j for j, i in enumerate(self.others)}}
        self._owner = np.array([owner[int(tag)] for tag in cost.tags], dtype=int)
        parts = []
        for o in range(2 + len(self.others)):
            mine = self._owner == o
            R_o = self._R[mine]
            parts.append((2.0 * (R_o.T * self._w_base[mine]) @ R_o).ravel())
        self._P_parts = np.array(parts)
        self._const = 0.0

        # ---- constraint rows: lo <= L [u; e] + (s, delta terms) + Lt theta <= hi ------------
        rows = constraint_rows(lay, prm, ego, self._d_expr, self._g_expr, self.ref is not None)
        self._L, self._Lt, self._lo, self._hi = rows.L, rows.Lt, rows.lo, rows.hi
        self._L_e = np.ascontiguousarray(rows.L[:, N:])  # the e columns (unit events)
        self._lo_rows, self._hi_rows = rows.lo.tolist(), rows.hi.tolist()
        self._row_slices = rows.slices
        self.m_core = rows.m
        # sides of each row that can ever be finite (the export's fixed row structure)
        self._has_lo = np.isfinite(self._lo)
        self._has_hi = np.isfinite(self._hi)

        # ---- the internal node problem (core + epigraph t), preallocated -------------------
        self.i_chance = self.m_core
        self.qp = node_problem(lay, rows, prm, self.grid, self.neg_log_p, self.budget,
                               self.slack_linear_weight)
        self._nuv = N + Gn  # u and e are the first N + G variables
        assert np.array_equal(np.r_[self.iu, self.ie], np.arange(self._nuv))
        # the u/e columns' scale: 1 for u, the events' std sigma for e (sigma is its view)
        self._scale = np.r_[np.ones(N), np.zeros(Gn)]
        self._sigma = self._scale[N:]
        self._tick: TickData | None = None
        # the per-tick coefficients of G, written through its column-major flat view
        self._Gflat = self.qp.G.ravel(order="F")
        assert np.shares_memory(self._Gflat, self.qp.G)
        self._entries = _Entries.create(rows.slices, lay, self.qp.G.shape[0])
        self._rows = {kind: r.tolist() for kind, r in rows.slices.items()}

        # ---- presolve: the interval model and the predecessor's position maps --------------
        self._iv = IntervalModel.from_params(prm)
        # with 0 <= 1 - t_s f <= 1 the ego's a, v, x are monotone in every input: interval
        # propagation over the input box is then exact (the affine bounds add nothing)
        self._monotone = self._iv.monotone
        self._vthr = prm.moving_speed_mps
        self._e_range = (float(self.grid[0]), float(self.grid[-1]))
        self._t_range = (float(self.neg_log_p.min()), float(self.neg_log_p.max()))
        self._t_centre = float(self.neg_log_p[self.M // 2])  # the centre cell's -ln p
        # the variables' bounds with the events off (e = 0, t at the centre cell's -ln p); the
        # update starts from them (and writes u, the modes and the slacks' upper bounds)
        lb, ub = self.qp.lb.copy(), self.qp.ub.copy()
        lb[self.ie] = ub[self.ie] = 0.0
        lb[self.it] = ub[self.it] = self._t_centre
        self._lb_off, self._ub_off = lb.tolist(), ub.tolist()
        # g(k) = x_p(k) - x(k) - (1 + m) tau v(k) - const, k = 1..N-1, and the gap d(k) =
        # x_p(k) - x(k) - l_v - m (tau v(k) + d_s + l_v), k = 1..N: the mean of x_p(k) (minus
        # the constant) as a map of theta, its spread over the events as a map of sigma
        xp_mean_map, d_mean_map, self._spread_map = predecessor_maps(
            lay, prm, self.n_unheard, self.grid)
        self._g_cm = (1 + self.n_unheard) * prm.headway_s
        self._d_cm = self.n_unheard * prm.headway_s
        self._prepare_safety(ego)
        no_map = np.zeros(self.n_theta)
        self._terms = _ThetaTerms.stack(
            rows=self._Lt, xp_mean=xp_mean_map, d_mean=d_mean_map,
            g0=self._g_expr[0].ct if self.ref is not None else no_map,
            w0=self._cw_t if self._terminal else no_map, residuals=self._Rt)

    def _prepare_safety(self, ego: tuple) -> None:
        """The constants of the safety options' per-tick work (docs/smpc.md)."""
        prm, N = self.params, self.N
        has_ref = self.ref is not None
        self._chance = prm.smpc.gap_constraint == "chance" and has_ref
        self._terminal = bool(prm.smpc.terminal_safety) and has_ref
        self._hold = bool(prm.smpc.eb_hold_below_guard)
        self._chance_bound = (ChanceBound(self.grid, self.neg_log_p, self.budget, N,
                                          prm.step_s) if self._chance else None)
        self._b_ego = -prm.input_min_mps2
        # the immediate predecessor's braking limit (the leader's for vehicle 1)
        self._b_pred = -(prm.leader_input_min_mps2 if self.vehicle == 1
                         else prm.input_min_mps2)
        self._span = float(self.grid[-1])
        if not self._terminal:
            return
        # w = v(N) + (a(N) + b) / f: the ego's stopping distance is at most max(w, 0)^2 / (2 b)
        _, ev, ea = ego
        f = prm.driveline_bandwidth_per_s
        self._cw_u = (ev[N].cu + ea[N].cu / f).tolist()
        self._cw_t = ev[N].ct + ea[N].ct / f
        self._w_const = self._b_ego / f
        self._r_term = int(self._row_slices["terminal"][0])
        self._Lterm_u = self._L[self._r_term, :N].tolist()

    def _layout_variables(self, lay: Layout) -> None:
        """The index layout (kept as attributes: the update and the views read them)."""
        self.layout = lay
        self.iu, self.ie, self.it = lay.iu, lay.ie, lay.it
        self.i_s, self.i_sv = lay.i_s, lay.i_sv
        self.ide, self.idv = lay.ide, lay.idv
        self.n_core = lay.n_core
        self._th_mu, self._th_nb = lay.th_mu, lay.th_nb
        self.n_theta = lay.n_theta
        self._theta = np.zeros(lay.n_theta)
        self._theta[0] = 1.0
        # theta's blocks as slices (each a contiguous range) and the first index of each
        # variable block
        self._th_mu_s = _as_slice(lay.th_mu)
        self._th_nb_s = tuple((i, i0, _as_slice(iv)) for i, (i0, iv) in lay.th_nb.items())
        self._o_e, self._o_t = int(lay.ie[0]), int(lay.it[0])
        self._o_de, self._o_dv = int(lay.ide[0]), int(lay.idv[0])

    # ------------------------------------------------------------------------------------------
    # per tick
    # ------------------------------------------------------------------------------------------

    def update(self, v_mps: float, a_mps2: float, u_prev_mps2: float, x_m: float,
               beliefs: dict[int, Belief] | None, *, presolve: bool = True) -> TickData:
        """Write one tick's data into the preallocated problem.

        Parameters
        ----------
        v_mps, a_mps2 : float
            The ego's speed and acceleration as the model should start from.
        u_prev_mps2 : float
            The input applied over the previous period (comfort bound at k = 0).
        x_m : float
            The ego's absolute position (beliefs are made ego-relative with it).
        beliefs : mapping of int to Belief
            Beliefs per in-neighbour; a missing one or ``source == "none"`` drops that
            neighbour's terms this tick (for the reference predecessor: its gap, modes and
            events as well).
        presolve : bool
            Fix the modes at k >= 1 whose sign the bounds decide (dropping their implied mode
            rows) and tighten the input bounds implied by the comfort constraint. Off: only
            the modes at k = 0 are fixed (a harder, equivalent problem, for testing).

        Returns
        -------
        TickData
        """
        beliefs = beliefs or {}
        ref_active, events_active, sigma, heard = self._write_theta(v_mps, a_mps2, u_prev_mps2,
                                                                    x_m, beliefs)
        T, qp, m = self._terms, self.qp, self.m_core
        terms = T.matrix.dot(self._theta)
        self._write_cost(heard, terms[T.residuals])
        self._write_event_columns(events_active)
        # every row's bounds: the static ones minus the theta terms (the writers' rows are
        # overwritten at the end)
        np.subtract(self._lo, terms[T.rows], out=qp.hl[:m])
        np.subtract(self._hi, terms[T.rows], out=qp.hu[:m])
        values = terms[:T.residuals.start].tolist()
        t = _Tick(v_mps=v_mps, a_mps2=a_mps2, u_prev_mps2=u_prev_mps2, presolve=presolve,
                  ref_active=ref_active, sigma=sigma, lt=values[T.rows],
                  xp_mean=values[T.xp_mean], d_mean=values[T.d_mean], w0=values[T.w0],
                  lb=self._lb_off.copy(), ub=self._ub_off.copy(),
                  spread=(self._spread_map.dot(self._sigma).tolist() if events_active
                          else [0.0] * self.N))
        if events_active:
            self._event_bounds(t)
        t.dv0 = 1 if v_mps > self._vthr else 0
        if ref_active and values[T.g0] <= 0.0:
            t.de0 = 1
        cap, eb_stop = _INF, False
        if self.params.smpc.safe_stop:
            cap = self._safe_stop_cap(v_mps, a_mps2, x_m, beliefs)
            # no input of the comfort band keeps the check: EB mode (the limit) at k = 0
            umin = self.params.input_min_mps2
            if t.de0 == 0 and cap < max(u_prev_mps2 + self.params.step_s * umin, umin):
                t.de0, eb_stop = 1, True
        bounds = self._presolve(t, presolve)
        t.u_lo, t.u_hi = list(bounds.u_lo), list(bounds.u_hi)
        if cap < t.u_hi[0]:
            t.u_hi[0] = max(cap, t.u_lo[0])
        N = self.N
        t.lb[:N] = t.u_lo  # u is the first N variables
        t.ub[:N] = t.u_hi
        self._guard_rows(t, bounds)
        gap_dev, terminal_off = None, True
        if ref_active:
            self._eb_mode_rows(t, bounds)
            if self._chance:
                gap_dev = self._chance_bound.deficits(t.sigma)
            if self._terminal:
                terminal_off = self._terminal_row(t, beliefs[self.ref], gap_dev)
        else:
            self._drop_reference_rows(t)
        self._soft_rows(t, bounds, gap_dev, terminal_off)
        self._eb_comfort_rows(t)
        if self._hold:
            self._eb_hold_rows(t)
        E = self._entries
        qp.hl[E.hl] = [h for kind in E.hl_blocks for h in t.hl[kind]]
        qp.hu[E.hu] = [h for kind in E.hu_blocks for h in t.hu[kind]]
        self._Gflat[E.g] = [c for w in E.g_writers for c in t.g[w]]
        qp.lb[:] = t.lb
        qp.ub[:] = t.ub
        self._tick = TickData(v0_mps=float(v_mps), a0_mps2=float(a_mps2),
                              u_prev_mps2=float(u_prev_mps2), ref_active=ref_active,
                              events_active=events_active, delta_e0=t.de0, delta_v0=t.dv0,
                              eb_safe_stop=eb_stop, u_cap_mps2=float(cap))
        return self._tick

    def _safe_stop_cap(self, v_mps: float, a_mps2: float, x_m: float,
                       beliefs: dict[int, Belief]) -> float:
        """The safe-stopping check's cap on u(0) from the immediate predecessor's belief at
        k = 0 (its speed's lower bound: mean - span std); ``inf`` without that belief."""
        b = beliefs.get(self.vehicle - 1)
        if b is None or b.source == "none":
            return _INF
        prm = self.params
        vp = float(b.v_mps[0]) - self._span * float(b.v_std_mps[0])
        return safe_stop_cap(float(b.x_m[0]) - x_m - prm.length_m, v_mps, a_mps2,
                             max(vp, 0.0), self._b_ego, self._b_pred,
                             prm.driveline_bandwidth_per_s, prm.step_s,
                             prm.smpc.safe_stop_margin_m)

    def _write_theta(self, v_mps: float, a_mps2: float, u_prev_mps2: float, x_m: float,
                     beliefs: dict[int, Belief]) -> tuple[bool, bool, list[float], np.ndarray]:
        """theta and the events' std sigma from the tick's data.

        Returns
        -------
        ref_active : bool
            The reference predecessor's belief is there.
        events_active : bool
            Its speed forecast is uncertain (sigma not all zero).
        sigma : list of float, length G
            The events' std (also written into ``_sigma``, the e columns' scale): the
            reference predecessor's speed forecast std at k = 0..G-1 when it is uncertain
            (some std > 0), else zero.
        heard : ndarray of float
            1.0 where the belief is there, else 0.0: [always 1.0, the reference predecessor,
            the other in-neighbours in order] (the cost's residuals of the others dropped).
        """
        n = self.N + 1
        theta = self._theta
        theta[TH_V0] = v_mps
        theta[TH_A0] = a_mps2
        theta[TH_UPREV] = u_prev_mps2
        ref_b = beliefs.get(self.ref) if self.ref is not None else None
        ref_active = ref_b is not None and ref_b.source != "none"
        sigma, events_active = [0.0] * self.G, False
        if ref_active:
            theta[TH_XP0] = ref_b.x_m[0] - x_m
            theta[self._th_mu_s] = ref_b.v_mps[:n]
            std = ref_b.v_std_mps[:self.G].tolist()
            if max(std) > 0.0:  # (a std is >= 0)
                sigma, events_active = std, True
        else:
            theta[TH_XP0] = 0.0
            theta[self._th_mu_s] = v_mps
        self._sigma[:] = sigma
        heard = [1.0, 1.0 if ref_active else 0.0]
        for i, i0, iv in self._th_nb_s:
            b = beliefs.get(i)
            heard.append(1.0 if b is not None and b.source != "none" else 0.0)
            if b is not None:
                theta[i0] = b.x_m[0] - x_m
                theta[iv] = b.v_mps[:n]
            else:
                theta[i0] = 0.0
                theta[iv] = v_mps
        return ref_active, events_active, sigma, np.array(heard)

    def _write_cost(self, heard: np.ndarray, r0: np.ndarray) -> None:
        """P's u/e block, c's u/e part and the dropped constant, from the residuals of the
        beliefs heard (the others' weights are 0) with e scaled by the events' std; ``r0``:
        the residuals at u = 0, e = 0."""
        nuv, scale = self._nuv, self._scale
        wr0 = self._w_base * heard[self._owner] * r0
        P_unit = heard.dot(self._P_parts).reshape(nuv, nuv)
        np.multiply(P_unit, np.multiply.outer(scale, scale), out=self.qp.P[:nuv, :nuv])
        np.multiply(scale, self._R2T.dot(wr0), out=self.qp.c[:nuv])
        self._const = float(wr0.dot(r0))

    def _write_event_columns(self, events_active: bool) -> None:
        """G's e columns: the rows' unit-event coefficients scaled by the events' std (zero with
        the events off; the u columns are static, but for the terminal row's)."""
        G_e = self.qp.G[:self.m_core, self.N:self._nuv]
        if events_active:
            np.multiply(self._L_e, self._sigma, out=G_e)
        else:
            G_e.fill(0.0)

    def _event_bounds(self, t: _Tick) -> None:
        """The bounds of e and t with the events on: the grid where the std is not zero (on a
        step with zero std an event changes nothing but its probability: the centre cell, the
        most probable, is optimal, the events-off bounds ``t`` starts from)."""
        o_e, o_t = self._o_e, self._o_t
        for k, sk in enumerate(t.sigma):
            if sk != 0.0:
                t.lb[o_e + k], t.ub[o_e + k] = self._e_range
                t.lb[o_t + k], t.ub[o_t + k] = self._t_range

    def _presolve(self, t: _Tick, presolve: bool) -> PresolveBounds:
        """The interval fixed point of :mod:`.presolve` from the tick's modes at k = 0."""
        # interval bound: g = x_p - x - (1 + m) tau v - const (x_p: mean +- the events)
        xp = (t.xp_mean, t.spread[:-1]) if t.ref_active else None
        v_one = self._vthr + MODE_MARGIN
        if self._monotone:
            return presolve_sweep(self._iv, t.v_mps, t.a_mps2, t.u_prev_mps2, t.dv0, t.de0, xp,
                                  presolve, v_one, self._g_cm)
        rv, rg = self._row_slices["mode_v_hi"], self._row_slices["mode_e_lo"]
        lt = np.array(t.lt)
        guard_rows = (self._L[rv] * self._scale, lt[rv])
        gap_rows = (self._L[rg] * self._scale, lt[rg]) if t.ref_active else None
        o_e, N = self._o_e, self.N
        return presolve_iterated(self._iv, t.v_mps, t.a_mps2, t.u_prev_mps2, t.dv0, t.de0, xp,
                                 presolve, v_one, self._g_cm, guard_rows, gap_rows,
                                 t.lb[o_e:o_e + N], t.ub[o_e:o_e + N])

    def _guard_rows(self, t: _Tick, bounds: PresolveBounds) -> None:
        """The moving guard's rows at k = 1..N-1: tight big-M values from the speed bounds,
        the modes the bounds decide fixed (their rows then implied and dropped)."""
        vthr = self._vthr
        v_one, v_zero = vthr + MODE_MARGIN, vthr - MODE_MARGIN
        o = self._o_dv
        t.lb[o] = t.ub[o] = float(t.dv0)
        hu, hl, coef_hi, coef_lo = [], [], [], []
        rows = zip(self._rows["mode_v_hi"], self._rows["mode_v_lo"], bounds.guard_lo,
                   bounds.guard_hi, strict=True)
        for i, (r_hi, r_lo, vl, vh) in enumerate(rows, start=o + 1):
            m_lo = vl - vthr if vl < vthr else 0.0
            coef_hi.append(vthr - vh if vh > vthr else 0.0)  # -M of v <= thr + M delta_v
            coef_lo.append(m_lo)
            one, zero = t.presolve and vl > v_one, t.presolve and vh < v_zero
            t.lb[i] = 1.0 if one else 0.0
            t.ub[i] = 0.0 if zero else 1.0
            if one or zero:  # the mode rows are then implied by the bounds that fixed it
                hu.append(_INF)
                hl.append(-_INF)
            else:
                hu.append(vthr - t.lt[r_hi])
                hl.append(m_lo + vthr - t.lt[r_lo])
        t.hu["mode_v_hi"], t.hl["mode_v_lo"] = hu, hl
        t.g["guard"] = coef_hi + coef_lo

    def _eb_mode_rows(self, t: _Tick, bounds: PresolveBounds) -> None:
        """The EB mode's rows at k = 1..N-1 as the guard's (from the bounds of g)."""
        o = self._o_de
        t.lb[o] = t.ub[o] = float(t.de0)
        hl, hu, coef_lo, coef_hi = [], [], [], []
        rows = zip(self._rows["mode_e_lo"], self._rows["mode_e_hi"], bounds.g_lo, bounds.g_hi,
                   strict=True)
        for i, (r_lo, r_hi, gl, gh) in enumerate(rows, start=o + 1):
            m_hi = gh if gh > 0.0 else 0.0
            coef_lo.append(-gl if gl < 0.0 else 0.0)
            coef_hi.append(m_hi)
            one, zero = t.presolve and gh < -MODE_MARGIN, t.presolve and gl > MODE_MARGIN
            t.lb[i] = 1.0 if one else 0.0
            t.ub[i] = 0.0 if zero else 1.0
            if one or zero:  # implied by the bounds that fixed the mode
                hl.append(-_INF)
                hu.append(_INF)
            else:
                hl.append(self._lo_rows[r_lo] - t.lt[r_lo])
                hu.append(m_hi - t.lt[r_hi])
        t.hl["mode_e_lo"], t.hu["mode_e_hi"] = hl, hu
        t.g["eb_mode"] = coef_lo + coef_hi

    def _drop_reference_rows(self, t: _Tick) -> None:
        """Without the reference predecessor's belief: its rows dropped (the gap, the EB mode's
        and the terminal rows), the EB modes 0 (the EB mode's coefficients 0, the terminal
        row's the static ones)."""
        o, N, rows = self._o_de, self.N, self._rows
        t.lb[o:o + N] = t.ub[o:o + N] = [0.0] * N
        for kind in ("gap", "mode_e_lo", "terminal"):
            t.hl[kind] = [-_INF] * len(rows[kind])
        t.hu["mode_e_hi"] = [_INF] * len(rows["mode_e_hi"])
        t.g["eb_mode"] = [0.0] * (len(rows["mode_e_lo"]) + len(rows["mode_e_hi"]))
        if self._terminal:
            t.g["terminal"] = self._Lterm_u

    def _terminal_row(self, t: _Tick, ref_belief: Belief, gap_dev: list[float] | None) -> bool:
        """The terminal safe-stopping row: d(N) + v_p,lo(N)^2 / (2 b_p) - (alpha w + beta)
        + s >= margin, ``alpha w + beta`` the secant of the ego's stopping distance over the
        interval of w = v(N) + (a(N) + b) / f on the presolved input box (the same box, the
        same row, with the presolve off). Writes its u coefficients and its bound (raised by
        the chance set's deficit ``gap_dev`` at k = N); returns True when the bounds imply it
        (dropped)."""
        N = self.N
        if t.presolve:
            u_lo, u_hi = t.u_lo, t.u_hi
        else:
            box = self._presolve(t, True)
            u_lo, u_hi = box.u_lo, box.u_hi
        w0 = t.w0 + self._w_const  # w's part without the inputs
        w_lo, w_hi = _box_range(self._cw_u, u_lo, u_hi, w0)
        alpha, beta = stop_secant(w_lo, w_hi, self._b_ego)
        gu = [lt - alpha * c for lt, c in zip(self._Lterm_u, self._cw_u, strict=True)]
        t.g["terminal"] = gu
        # the predecessor's stopping distance from its lowest speed (mean - span std, >= 0)
        vpl = max(float(self._theta[self._th_mu[N]])
                  - self._span * float(ref_belief.v_std_mps[N]), 0.0)
        bound = (self.params.smpc.terminal_margin_m - t.lt[self._r_term] + alpha * w0 + beta
                 - vpl * vpl / (2.0 * self._b_pred))
        if gap_dev is not None:
            bound += gap_dev[N - 1]
        implied = False
        if t.presolve:
            low = _box_range(gu, u_lo, u_hi, 0.0)[0]
            if gap_dev is None:  # the events' box (nominal reading)
                low -= t.spread[N - 1]
            implied = low > bound
        t.hl["terminal"] = [-_INF if implied else bound]
        return implied

    def _soft_rows(self, t: _Tick, bounds: PresolveBounds, gap_dev: list[float] | None,
                   terminal_off: bool) -> None:
        """The soft rows' bounds (the speed rows', the gap rows' with the reference: raised by
        the chance set's deficits ``gap_dev``, None: the nominal reading); rows the bounds
        already satisfy dropped, a slack without rows left fixed to 0 (its only term is then
        its penalty, so 0 is its optimum). ``terminal_off``: no terminal row left on the gap
        slack."""
        lt, lo, hi, rows = t.lt, self._lo_rows, self._hi_rows, self._rows
        speed_lo = [lo[r] - lt[r] for r in rows["speed_lo"]]
        speed_hi = [hi[r] - lt[r] for r in rows["speed_hi"]]
        if t.ref_active:
            gap = [lo[r] - lt[r] for r in rows["gap"]]
            if gap_dev is not None:
                gap = [g + dk for g, dk in zip(gap, gap_dev, strict=True)]
        sv_off = s_off = False
        if t.presolve:
            vmax = self.params.speed_max_mps
            v_lo, v_hi = bounds.v_lo[1:], bounds.v_hi[1:]  # k = 1..N
            sv_off = True
            for k, (vl, vh) in enumerate(zip(v_lo, v_hi, strict=True)):
                if vl > 0.0:
                    speed_lo[k] = -_INF
                else:
                    sv_off = False
                if vh < vmax:
                    speed_hi[k] = _INF
                else:
                    sv_off = False
            s_off = True
            if t.ref_active:
                spread = gap_dev if gap_dev is not None else t.spread
                box = zip(t.d_mean, spread, bounds.x_hi[1:], v_hi, strict=True)
                for k, (dm, ds, xh, vh) in enumerate(box):
                    if dm - ds - xh - self._d_cm * vh > 0.0:  # d(k) > 0 over the box
                        gap[k] = -_INF
                    else:
                        s_off = False
                s_off = s_off and terminal_off
        t.hl["speed_lo"], t.hu["speed_hi"] = speed_lo, speed_hi
        if t.ref_active:
            t.hl["gap"] = gap
        t.ub[self.i_sv] = 0.0 if sv_off else _INF
        t.ub[self.i_s] = 0.0 if s_off else _INF

    def _eb_comfort_rows(self, t: _Tick) -> None:
        """The EB rows (u = u_min in EB while moving) and the comfort rows' big-M values."""
        prm = self.params
        ts, umin, umax = prm.step_s, prm.input_min_mps2, prm.input_max_mps2
        o_de, o_dv = self._o_de, self._o_dv
        # -- emergency braking forces u = u_min: u(k) <= u_min + D_k (2 - delta_e - delta_v)
        d = [u - umin for u in t.u_hi]
        hu = []
        for k, (r, dk) in enumerate(zip(self._rows["eb"], d, strict=True)):
            # with either mode fixed to 0 the row reads u(k) <= u_hi(k): implied
            implied = t.presolve and (t.ub[o_de + k] == 0.0 or t.ub[o_dv + k] == 0.0)
            hu.append(_INF if implied else umin + 2.0 * dk - t.lt[r])
        t.hu["eb"] = hu
        # -- comfort rows, relaxed by delta_e (big-M from the input bounds); while moving, EB
        # mode means u = u_min: the upper comfort bound then holds by itself, so it needs no
        # relaxation (exact, and a much tighter relaxation)
        m_up, m_down = [], []
        prev_lo = prev_hi = t.u_prev_mps2  # u(k - 1)'s bounds
        for u_lo, u_hi, moving in zip(t.u_lo, t.u_hi, t.lb[o_dv:o_dv + self.N], strict=True):
            up = u_hi - prev_lo - ts * umax
            down = ts * umin - (umin - prev_hi)
            m_up.append(-up if up > 0.0 and moving != 1.0 else 0.0)
            m_down.append(down if down > 0.0 else 0.0)
            prev_lo, prev_hi = u_lo, u_hi
        t.g["eb_comfort"] = d + d + m_up + m_down

    def _eb_hold_rows(self, t: _Tick) -> None:
        """EB never accelerates, also below the moving guard: u(k) <= M_k (1 - delta_e(k)),
        M_k = max(u_hi(k), 0); implied (dropped) where delta_e(k) is fixed to 0 or
        u_hi(k) <= 0."""
        big_m = [u if u > 0.0 else 0.0 for u in t.u_hi]
        o_de = self._o_de
        hu = []
        for k, (r, mk) in enumerate(zip(self._rows["eb_hold"], big_m, strict=True)):
            implied = t.presolve and (t.ub[o_de + k] == 0.0 or mk == 0.0)
            hu.append(_INF if implied else mk - t.lt[r])
        t.hu["eb_hold"] = hu
        t.g["eb_hold"] = big_m

    # ------------------------------------------------------------------------------------------
    # views of the solution and the export
    # ------------------------------------------------------------------------------------------

    @property
    def tick(self) -> TickData:
        """The data of the last :meth:`update`."""
        if self._tick is None:
            raise RuntimeError("update() has not been called")
        return self._tick

    @property
    def constant(self) -> float:
        """The cost's constant dropped from ``objective`` at the last update."""
        return self._const

    def rollout(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ego's relative positions, speeds and accelerations at k = 1..N for a solution.

        Parameters
        ----------
        x : ndarray
            A solution in the export's (or the internal problem's) variable order.
        """
        u = np.asarray(x)[self.iu]
        t = self._tick
        s0 = np.array([0.0, t.v0_mps, t.a0_mps2])
        traj = self._Su[1:] @ u + self._S0[1:] @ s0
        return traj[:, 0], traj[:, 1], traj[:, 2]

    def export(self) -> MIQP:
        """The plain one-hot MIQP of the current tick (variables: core, then w)."""
        qp = self.qp
        nc, Gn, M = self.n_core, self.G, self.M
        n = nc + Gn * M
        iw = nc + np.arange(Gn * M).reshape(Gn, M)
        P = np.zeros((n, n))
        P[:nc, :nc] = qp.P[:nc, :nc]
        c = np.zeros(n)
        c[:nc] = qp.c[:nc]
        c[iw] = self.params.smpc.prob_weight * self.neg_log_p[None, :]
        # equalities: one-hot and link e_k = c' w_k
        A = np.zeros((2 * Gn, n))
        b = np.zeros(2 * Gn)
        for k in range(Gn):
            A[k, iw[k]] = 1.0
            b[k] = 1.0
            A[Gn + k, self.ie[k]] = 1.0
            A[Gn + k, iw[k]] = -self.grid
        # inequalities: every side of a core row that can be finite, then the chance row
        m = self.m_core
        Gc = qp.G[:m, :nc]
        hi_rows = np.flatnonzero(self._has_hi)
        lo_rows = np.flatnonzero(self._has_lo)
        Gx = np.zeros((len(hi_rows) + len(lo_rows) + 1, n))
        h = np.zeros(Gx.shape[0])
        Gx[: len(hi_rows), :nc] = Gc[hi_rows]
        h[: len(hi_rows)] = qp.hu[hi_rows]
        o = len(hi_rows)
        Gx[o: o + len(lo_rows), :nc] = -Gc[lo_rows]
        h[o: o + len(lo_rows)] = -qp.hl[lo_rows]
        Gx[-1, iw] = self.neg_log_p[None, :]
        h[-1] = self.budget
        lb = np.zeros(n)
        ub = np.ones(n)
        lb[:nc] = qp.lb[:nc]
        ub[:nc] = qp.ub[:nc]
        if not self._tick.events_active:
            lb[iw] = 0.0
            ub[iw] = 0.0
            lb[iw[:, M // 2]] = ub[iw[:, M // 2]] = 1.0
        integer = np.r_[self.ide, self.idv, iw.ravel()]
        extras = {"event_groups": iw, "event_grid": self.grid.copy(),
                  "event_link": self.ie.copy(), "constant": np.array(self._const)}
        return MIQP(P=P, c=c, A_eq=A, b_eq=b, G=Gx, h=h, lb=lb, ub=ub, integer=integer,
                    extras=extras)

    def to_export(self, x_int: np.ndarray) -> np.ndarray:
        """Map an internal-problem solution to the export's variable order (w one-hot)."""
        nc, Gn, M = self.n_core, self.G, self.M
        out = np.zeros(nc + Gn * M)
        out[:nc] = x_int[:nc]
        e = x_int[self.ie]
        j = np.abs(e[:, None] - self.grid[None, :]).argmin(axis=1)
        out[nc + np.arange(Gn) * M + j] = 1.0
        out[self.ie] = self.grid[j]
        return out

    def chance_log_prob(self, x_export: np.ndarray) -> float:
        """ln pi(w) of an export solution."""
        w = np.asarray(x_export)[self.n_core:].reshape(self.G, self.M)
        return float(-(w * self.neg_log_p[None, :]).sum())
