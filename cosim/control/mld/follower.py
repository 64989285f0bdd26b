"""The follower MIQP: built once per vehicle from its parts, written per tick (the hot path).

:class:`FollowerMLD` composes the build-time parts (:mod:`.layout`, :mod:`.cost`, :mod:`.rows`,
:mod:`.presolve`) and owns the per-tick update, split by what it writes: the data vector theta
and the active terms, the cost, the constraint matrix, the events' bounds, the presolve (the
interval fixed point), the mode rows, the safety options' rows (the chance-set gap bound, the
terminal safe-stopping row), the soft rows, the EB and comfort rows (and the EB hold rows).
"""

from __future__ import annotations

import math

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
    predecessor_maps,
    presolve_iterated,
    presolve_sweep,
)
from .rows import constraint_rows, node_problem
from .safety import ChanceBound, derived_slack_linear_weight, safe_stop_cap, stop_secant

__all__ = ["FollowerMLD"]

_INF = math.inf
_any = np.logical_or.reduce  # ndarray.any without its Python wrapper
_dot = getattr(np.dot, "_implementation", np.dot)  # np.dot without the array-function dispatch


def _mv(A: np.ndarray):
    """The matrix-vector product to use with ``A`` (same numbers as ``A @ x``): ``np.dot``
    (less call overhead than the matmul gufunc) for a matrix of at least two rows, where
    both reach OpenBLAS's dgemv with the same kernel and arguments (numpy passes the
    row-major no-transpose call, matmul the column-major transposed one, which OpenBLAS
    maps onto each other); ``np.matmul`` otherwise (np.dot takes a single-row matrix as a
    vector, ddot, and copies a non-contiguous one: other summations)."""
    ok = A.ndim == 2 and A.shape[0] >= 2 and (A.flags.c_contiguous or A.flags.f_contiguous)
    return _dot if ok else np.matmul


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
        self.grid, self.neg_log_p = event_grid(prm.event_grid_points, prm.event_grid_span_sigma)
        self.M = self.grid.size
        self.G = Gn = N  # event groups at k = 0..N-1
        self.budget = -N * math.log(prm.chance_level_per_step)
        # the slacks' linear weight in effect: explicit, or derived (-1) for this vehicle
        self.slack_linear_weight = (
            prm.slack_linear_weight if prm.slack_linear_weight >= 0.0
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
        self._R, self._Rt = cost.R, cost.Rt
        self._w_base, self._tags = cost.weights, cost.tags
        self._w = self._w_base.copy()
        self._active_key: tuple | None = None
        self._P_unit = np.zeros((N + Gn, N + Gn))
        self._r0 = np.zeros(self._R.shape[0])
        self._const = 0.0

        # ---- constraint rows: lo <= L [u; e] + (s, delta terms) + Lt theta <= hi ------------
        rows = constraint_rows(lay, prm, ego, self._d_expr, self._g_expr, self.ref is not None)
        self._L, self._Lt, self._lo, self._hi = rows.L, rows.Lt, rows.lo, rows.hi
        self._s_coef, self._sv_coef = rows.s_coef, rows.sv_coef
        self._row_slices = rows.slices
        self.m_core = rows.m
        self._lt = np.zeros(self.m_core)
        # sides of each row that can ever be finite (the export's fixed row structure)
        self._has_lo = np.isfinite(self._lo)
        self._has_hi = np.isfinite(self._hi)

        # ---- the internal node problem (core + epigraph t), preallocated -------------------
        self.i_chance = self.m_core
        self.qp = node_problem(lay, rows, prm, self.grid, self.neg_log_p, self.budget,
                               self.slack_linear_weight)
        self._nuv = N + Gn  # u and e are the first N + G variables
        assert np.array_equal(np.r_[self.iu, self.ie], np.arange(self._nuv))
        self._sigma = np.zeros(Gn)
        self._sigma_zero = True  # sigma (and the events' part of the scale) all 0.0
        self._scale = np.ones(N + Gn)
        self._scale_zero = False  # the events' part of the scale all 0.0
        self._wr_buf = np.zeros(self._R.shape[0])  # w * r0 and r0 * r0 (per tick)
        self._rr_buf = np.zeros(self._R.shape[0])
        self._tick: TickData | None = None

        # ---- presolve: the interval model and the predecessor's position maps --------------
        self._iv = IntervalModel.from_params(prm)
        # with 0 <= 1 - t_s f <= 1 the ego's a, v, x are monotone in every input: interval
        # propagation over the input box is then exact (the affine bounds add nothing)
        self._monotone = self._iv.monotone
        # g(k) = x_p(k) - x(k) - (1 + m) tau v(k) - const, k = 1..N-1, and the gap d(k) =
        # x_p(k) - x(k) - l_v - m (tau v(k) + d_s + l_v), k = 1..N: the mean of x_p(k) (minus
        # the constant) as a map of theta, the events' spread as a map of sigma
        (self._xp_mean_map, self._xp_spread_map, self._d_mean_map,
         self._d_spread_map) = predecessor_maps(lay, prm, self.n_unheard, self.grid)
        self._g_cm = (1 + self.n_unheard) * prm.headway_s
        self._d_cm = self.n_unheard * prm.headway_s
        self._prepare_safety(ego)
        self._prepare_hot_path()

    def _prepare_safety(self, ego: tuple) -> None:
        """The constants of the safety options' per-tick work (docs/smpc.md)."""
        prm, N = self.params, self.N
        has_ref = self.ref is not None
        self._chance = prm.gap_constraint == "chance" and has_ref
        self._terminal = bool(prm.terminal_safety) and has_ref
        self._hold = bool(prm.eb_hold_below_guard)
        self._safety = self._chance or self._terminal
        self._chance_bound = (ChanceBound(self.grid, self.neg_log_p, self.budget, N,
                                          prm.step_s) if self._chance else None)
        self._ref_std_N = 0.0
        self._b_ego = -prm.input_min_mps2
        # the immediate predecessor's braking limit (the leader's for vehicle 1)
        self._b_pred = -(prm.leader_input_min_mps2 if self.vehicle == 1
                         else prm.input_min_mps2)
        self._span = float(self.grid[-1])
        self._safe_stop = bool(prm.safe_stop)
        self._ts_umin = prm.step_s * prm.input_min_mps2
        self._umin = prm.input_min_mps2
        if not self._terminal:
            return
        # w = v(N) + (a(N) + b) / f: the ego's stopping distance is at most max(w, 0)^2 / (2 b)
        _, ev, ea = ego
        f = prm.driveline_bandwidth_per_s
        self._f = f
        self._cw_u = ev[N].cu + ea[N].cu / f
        self._cw_u_list = self._cw_u.tolist()
        self._cw_t = ev[N].ct + ea[N].ct / f
        self._r_term = int(self._row_slices["terminal"][0])
        self._Lterm_u = self._L[self._r_term, :N].copy()
        self._Lterm_u_list = self._Lterm_u.tolist()

    def _layout_variables(self, lay: Layout) -> None:
        """The index layout (kept as attributes: the hot path and the views read them)."""
        self.layout = lay
        self.iu, self.ie, self.it = lay.iu, lay.ie, lay.it
        self.i_s, self.i_sv = lay.i_s, lay.i_sv
        self.ide, self.idv = lay.ide, lay.idv
        self.n_core = lay.n_core
        self._th_mu, self._th_nb = lay.th_mu, lay.th_nb
        self.n_theta = lay.n_theta
        self._theta = np.zeros(lay.n_theta)
        self._theta[0] = 1.0

    def _prepare_hot_path(self) -> None:
        """Index helpers of :meth:`update` (slices and flat indices instead of fancy indexing)."""
        m_all = self.qp.G.shape[0]
        self._s_de = slice(int(self.ide[0]), int(self.ide[-1]) + 1)
        self._s_dv = slice(int(self.idv[0]), int(self.idv[-1]) + 1)
        self._s_mu = slice(int(self._th_mu[0]), int(self._th_mu[-1]) + 1)
        self._nb_slots = tuple((i, i0, slice(int(iv[0]), int(iv[-1]) + 1))
                               for i, (i0, iv) in self._th_nb.items())
        assert all(np.array_equal(np.arange(s.start, s.stop), a) for s, a in (
            (self._s_de, self.ide), (self._s_dv, self.idv), (self._s_mu, self._th_mu)))

        def flat(kind: str, cols: np.ndarray) -> np.ndarray:
            """Fortran-order flat indices of the pairs (row k of block ``kind``, cols[k])."""
            return cols * m_all + self._row_slices[kind]

        self._f_vhi = flat("mode_v_hi", self.idv[1:])
        self._f_vlo = flat("mode_v_lo", self.idv[1:])
        self._f_elo = flat("mode_e_lo", self.ide[1:]) if self.ref is not None else None
        self._f_ehi = flat("mode_e_hi", self.ide[1:]) if self.ref is not None else None
        self._f_eb_e = flat("eb", self.ide)
        self._f_eb_v = flat("eb", self.idv)
        self._f_chi = flat("comfort_hi", self.ide)
        self._f_clo = flat("comfort_lo", self.ide)
        # the per-tick G entries in the order update() produces them (without the EB-mode
        # rows when the reference predecessor's terms are off: they are not written then)
        parts = [self._f_vhi, self._f_vlo]
        if self.ref is not None:
            parts += [self._f_elo, self._f_ehi]
        tail = [self._f_eb_e, self._f_eb_v, self._f_chi, self._f_clo]
        if self._hold:
            tail.append(flat("eb_hold", self.ide))
        self._f_all = np.concatenate(parts + tail)
        self._f_noref = np.concatenate(parts[:2] + tail)
        # with the terminal row's u coefficients last (written in the same flat assignment;
        # its entries are disjoint from the others': u columns against e and v columns)
        self._f_all_term = None
        if self._terminal:
            self._f_all_term = np.concatenate(
                [self._f_all, np.arange(self.N) * m_all + self._r_term])
            assert np.unique(self._f_all_term).size == self._f_all_term.size
        self._gu_term: list[float] | None = None
        self._i_mu_N = int(self._th_mu[self.N])
        self._rows_list = {kind: r.tolist() for kind, r in self._row_slices.items()}
        self._grid_lo = float(self.grid[0])
        self._grid_hi = float(self.grid[-1])
        self._Gflat = self.qp.G.ravel(order="F")
        # views of the per-tick blocks (written in place; R.T: the same transposed view)
        nuv = self._nuv
        self._P_ue = self.qp.P[:nuv, :nuv]
        self._c_ue = self.qp.c[:nuv]
        self._G_ue = self.qp.G[:self.m_core, :nuv]
        self._RT = self._R.T
        # the per-tick matrix-vector products (see _mv)
        self._Rt_mv, self._RT_mv, self._Lt_mv = _mv(self._Rt), _mv(self._RT), _mv(self._Lt)
        self._xpm_mv, self._xps_mv = _mv(self._xp_mean_map), _mv(self._xp_spread_map)
        self._dm_mv, self._ds_mv = _mv(self._d_mean_map), _mv(self._d_spread_map)
        self._g0_ct = self._g_expr[0].ct if self._g_expr else None
        self._dsp_last = self._d_spread_map[self.N - 1]
        assert np.shares_memory(self._Gflat, self.qp.G)
        self._vthr = self.params.moving_speed_mps
        self._nlp_min = float(self.neg_log_p.min())
        self._nlp_max = float(self.neg_log_p.max())
        self._nlp_mid = float(self.neg_log_p[self.M // 2])
        self._zeros_G = [0.0] * self.G
        self._mids_G = [self._nlp_mid] * self.G
        # the u/e blocks of P and G depend on the tick only through the events' scale: with
        # the events off they are the same every tick (rewritten only when they change)
        self._static_ue = False
        # the guard's and the EB mode's rows of the constraint matrix (non-monotone presolve)
        self._r_vhi = self._row_slices["mode_v_hi"]
        self._r_elo = self._row_slices["mode_e_lo"]
        # the events' spread terms with sigma all 0.0 (the same products on the same zero
        # array, computed once: the ticks with the events off reuse them)
        assert not _any(self._sigma)
        self._xps_zero = self._xps_mv(self._xp_spread_map, self._sigma).tolist()
        self._ds_zero = self._ds_mv(self._d_spread_map, self._sigma).tolist()
        self._dsp_zero = float(_dot(self._dsp_last, self._sigma))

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
        # Hot path (once per follower and tick): slices and flat indices instead of fancy
        # indexing, Python floats for the length-N recursions and the row and variable bounds
        # (written back once per array; the per-tick G entries in one flat assignment), the
        # static u/e blocks of P and G written only when they change. Every value is computed
        # with the same operations, in the same order, as the elementwise form it replaces.
        ref_active, events_active = self._write_theta(v_mps, a_mps2, u_prev_mps2, x_m,
                                                      beliefs or {})
        self._write_cost(events_active)
        lt, Ls = self._write_row_matrix(events_active)
        qp = self.qp
        hl = (self._lo - lt).tolist()
        hu = (self._hi - lt).tolist()
        ltl = lt.tolist()
        lb = qp.lb.tolist()
        ub = qp.ub.tolist()
        self._event_bounds(lb, ub, events_active)
        dv0 = 1 if v_mps > self._vthr else 0
        de0 = (1 if float(_dot(self._g0_ct, self._theta)) <= 0.0 else 0) if ref_active else 0
        cap, eb_stop = _INF, False
        if self._safe_stop:
            cap = self._safe_stop_cap(v_mps, a_mps2, x_m, beliefs)
            # no input of the comfort band keeps the check: EB mode (the limit) at k = 0
            lo = u_prev_mps2 + self._ts_umin
            if de0 == 0 and cap < (lo if lo > self._umin else self._umin):
                de0, eb_stop = 1, True
        u_lo, u_hi, x_lo, x_hi, v_lo, v_hi, ghi, glo, vl, vh = self._presolve(
            v_mps, a_mps2, u_prev_mps2, dv0, de0, ref_active, presolve, lb, ub, lt, Ls)
        N = self.N
        if cap < u_hi[0]:
            u_hi[0] = cap if cap > u_lo[0] else u_lo[0]
        ub[0:N] = u_hi
        lb[0:N] = u_lo
        gv = self._mode_rows(vl, vh, ghi, glo, dv0, de0, ref_active, presolve, hl, hu, lb, ub,
                             ltl)
        gap_dev, term_off = None, True
        self._gu_term = None
        if self._safety and ref_active:
            if self._terminal:
                self._ref_std_N = float(beliefs[self.ref].v_std_mps[N])
            gap_dev, term_off = self._safety_rows(
                v_mps, a_mps2, u_prev_mps2, dv0, de0, presolve, u_lo, u_hi, hl, lb, ub, lt, Ls,
                ltl)
        self._soft_rows(x_hi, v_lo, v_hi, ref_active, presolve, hl, lb, ub, hu, gap_dev,
                        term_off)
        self._eb_comfort_rows(u_lo, u_hi, u_prev_mps2, presolve, hu, lb, ub, ltl, gv)
        if self._hold:
            self._eb_hold_rows(u_hi, presolve, hu, ub, ltl, gv)
        if not ref_active:
            self._Gflat[self._f_noref] = gv
        elif self._gu_term is not None:  # the terminal row's u coefficients, this tick's
            gv += self._gu_term
            self._Gflat[self._f_all_term] = gv
        else:
            self._Gflat[self._f_all] = gv
        m = self.m_core
        qp.hl[:m] = hl
        qp.hu[:m] = hu
        qp.lb[:] = lb
        qp.ub[:] = ub
        self._tick = TickData(v0_mps=float(v_mps), a0_mps2=float(a_mps2),
                              u_prev_mps2=float(u_prev_mps2), ref_active=ref_active,
                              events_active=events_active, delta_e0=int(de0),
                              delta_v0=int(dv0), eb_safe_stop=eb_stop, u_cap_mps2=float(cap))
        return self._tick

    def _safe_stop_cap(self, v_mps: float, a_mps2: float, x_m: float,
                       beliefs: dict[int, Belief] | None) -> float:
        """The safe-stopping check's cap on u(0) from the immediate predecessor's belief at
        k = 0 (its speed's lower bound: mean - span std); ``inf`` without that belief."""
        b = beliefs.get(self.vehicle - 1) if beliefs else None
        if b is None or b.source == "none":
            return _INF
        prm = self.params
        vp = float(b.v_mps[0]) - self._span * float(b.v_std_mps[0])
        return safe_stop_cap(float(b.x_m[0]) - x_m - prm.length_m, v_mps, a_mps2,
                             vp if vp > 0.0 else 0.0, self._b_ego, self._b_pred,
                             prm.driveline_bandwidth_per_s, prm.step_s,
                             prm.safe_stop_margin_m)

    def _write_theta(self, v_mps: float, a_mps2: float, u_prev_mps2: float, x_m: float,
                     beliefs: dict[int, Belief]) -> tuple[bool, bool]:
        """theta and the events' std sigma from the tick's data; the cost weights of the
        in-neighbours heard this tick. Returns (reference active, events active)."""
        N, Gn = self.N, self.G
        theta = self._theta
        theta[TH_V0] = v_mps
        theta[TH_A0] = a_mps2
        theta[TH_UPREV] = u_prev_mps2
        ref_b = beliefs.get(self.ref) if self.ref is not None else None
        ref_active = ref_b is not None and ref_b.source != "none"
        sigma = self._sigma
        if ref_active:
            theta[TH_XP0] = ref_b.x_m[0] - x_m
            theta[self._s_mu] = ref_b.v_mps[: N + 1]
            # written straight into sigma (the same float64 values), zeroed if all are 0
            sigma[:] = ref_b.v_std_mps[:Gn]
            events_active = bool(np.count_nonzero(sigma > 0.0))  # (cheaper than any())
            self._sigma_zero = False
        else:
            theta[TH_XP0] = 0.0
            theta[self._s_mu] = v_mps
            events_active = False
        if not events_active and not self._sigma_zero:
            sigma[:] = 0.0
            self._sigma_zero = True
        active = [ref_active]
        for i, i0, iv in self._nb_slots:
            b = beliefs.get(i)
            active.append(b is not None and b.source != "none")
            if b is not None:
                theta[i0] = b.x_m[0] - x_m
                theta[iv] = b.v_mps[: N + 1]
            else:
                theta[i0] = 0.0
                theta[iv] = v_mps
        key = tuple(active)
        if key != self._active_key:
            w = self._w_base.copy()
            if not ref_active:
                w[self._tags == -2] = 0.0
            for i, ok in zip(self.others, active[1:], strict=True):
                if not ok:
                    w[self._tags == i] = 0.0
            self._w = w
            self._P_unit = 2.0 * (self._R.T * w) @ self._R
            self._active_key = key
            self._static_ue = False
        return ref_active, events_active

    def _write_cost(self, events_active: bool) -> None:
        """P's u/e block (when it can have changed), c's u/e part and the dropped constant."""
        scale = self._scale
        if not (self._sigma_zero and self._scale_zero):  # else already all 0.0
            scale[self.N:] = self._sigma
            self._scale_zero = self._sigma_zero
        r0 = self._Rt_mv(self._Rt, self._theta)
        self._r0 = r0
        if events_active or not self._static_ue:
            # P_unit * outer(scale, scale), written in place
            np.multiply(self._P_unit, scale[:, None] * scale, out=self._P_ue)
        w, wr, rr = self._w, self._wr_buf, self._rr_buf
        np.multiply(w, r0, out=wr)
        np.multiply(scale, 2.0 * self._RT_mv(self._RT, wr), out=self._c_ue)
        np.multiply(r0, r0, out=rr)
        self._const = float(_dot(w, rr))

    def _write_row_matrix(self, events_active: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """G's u/e block (when it can have changed) and the rows' theta terms ``Lt theta``.
        Returns ``(Lt theta, the scaled u/e block or None when not rewritten)``."""
        lt = self._Lt_mv(self._Lt, self._theta)
        self._lt = lt
        Ls = None
        if not self._monotone:
            Ls = self._L * self._scale
            self._G_ue[...] = Ls
        elif events_active or not self._static_ue:
            # the monotone presolve does not read the scaled block: written in place
            np.multiply(self._L, self._scale, out=self._G_ue)
        self._static_ue = not events_active
        return lt, Ls

    def _event_bounds(self, lb: list[float], ub: list[float], events_active: bool) -> None:
        """The bounds of e and t: the grid where the events are on, else the centre cell."""
        o_e, o_t = self.N, self.n_core
        if events_active:
            g_lo, g_hi = self._grid_lo, self._grid_hi
            for k, sk in enumerate(self._sigma.tolist()):
                # an event on a step with zero std changes nothing but its probability: the
                # centre cell (the most probable) is optimal
                if sk == 0.0:
                    lb[o_e + k] = ub[o_e + k] = 0.0
                    lb[o_t + k] = ub[o_t + k] = self._nlp_mid
                else:
                    lb[o_e + k], ub[o_e + k] = g_lo, g_hi
                    lb[o_t + k], ub[o_t + k] = self._nlp_min, self._nlp_max
        else:
            G = self.G
            lb[o_e:o_e + G] = ub[o_e:o_e + G] = self._zeros_G
            lb[o_t:o_t + G] = ub[o_t:o_t + G] = self._mids_G

    def _presolve(self, v_mps: float, a_mps2: float, u_prev_mps2: float, dv0: int, de0: int,
                  ref_active: bool, presolve: bool, lb: list[float], ub: list[float],
                  lt: np.ndarray, Ls: np.ndarray | None) -> tuple:
        """The interval fixed point of :mod:`.presolve`: u_lo, u_hi, x_lo, x_hi, v_lo, v_hi,
        the EB mode's bounds g_hi, g_lo and the guard's speed bounds at k = 1..N-1."""
        N = self.N
        v_one = self._vthr + MODE_MARGIN
        if ref_active:
            # interval bound: g = x_p - x - (1 + m) tau v - const (x_p: mean +- the events)
            xp = (self._xpm_mv(self._xp_mean_map, self._theta).tolist(),
                  self._xps_mv(self._xp_spread_map, self._sigma).tolist()
                  if not self._sigma_zero else self._xps_zero[:])
        else:
            xp = None
        if self._monotone:
            u_lo, u_hi, x_lo, x_hi, v_lo, v_hi, ghi, glo = presolve_sweep(
                self._iv, v_mps, a_mps2, u_prev_mps2, dv0, de0, xp, presolve, v_one,
                self._g_cm)
            return u_lo, u_hi, x_lo, x_hi, v_lo, v_hi, ghi, glo, v_lo[1:N], v_hi[1:N]
        rv, rg = self._r_vhi, self._r_elo
        return presolve_iterated(
            self._iv, v_mps, a_mps2, u_prev_mps2, dv0, de0, xp, presolve, v_one, self._g_cm,
            (Ls[rv], lt[rv]), (Ls[rg], lt[rg]) if ref_active else None, lb[N:2 * N],
            ub[N:2 * N])

    def _mode_rows(self, vl: list[float], vh: list[float], ghi: list[float] | None,
                   glo: list[float] | None, dv0: int, de0: int, ref_active: bool,
                   presolve: bool, hl: list[float], hu: list[float], lb: list[float],
                   ub: list[float], ltl: list[float]) -> list[float]:
        """The moving guard's and the EB mode's rows: tight big-M values from the bounds, the
        modes the bounds decide fixed (their rows then implied and dropped). Returns the
        per-tick G entries so far (in the order of ``_f_all``)."""
        N = self.N
        inf = _INF
        vthr, tie = self._vthr, MODE_MARGIN
        v_one, v_zero = vthr + tie, vthr - tie
        rows = self._rows_list
        o_de, o_dv = self._s_de.start, self._s_dv.start
        # -- moving guard
        lb[o_dv] = ub[o_dv] = float(dv0)
        gv: list[float] = []
        mls = []
        i = o_dv + 1
        for vlk, vhk, r_lo, r_hi in zip(vl, vh, rows["mode_v_lo"], rows["mode_v_hi"], strict=True):
            y = vhk - vthr
            gv.append(-(y if not y < 0.0 else 0.0))  # -np.maximum(y, 0.0)
            y = vlk - vthr
            ml = y if not y > 0.0 else 0.0  # np.minimum(y, 0.0)
            mls.append(ml)
            hl[r_lo] = ml + vthr - ltl[r_lo]
            hu[r_hi] = vthr - ltl[r_hi]
            if presolve:
                one, zero = vlk > v_one, vhk < v_zero
                lb[i] = 1.0 if one else 0.0
                ub[i] = 0.0 if zero else 1.0
                if one or zero:  # the mode rows are then implied by the bounds that fixed it
                    hu[r_hi] = inf
                    hl[r_lo] = -inf
            else:
                lb[i] = 0.0
                ub[i] = 1.0
            i += 1
        gv += mls
        # -- emergency-braking mode
        if ref_active:
            mhs = []
            lb[o_de] = ub[o_de] = float(de0)
            i = o_de + 1
            for ghk, glk, r_lo, r_hi in zip(ghi, glo, rows["mode_e_lo"], rows["mode_e_hi"],
                                            strict=True):
                mh = ghk if not ghk < 0.0 else 0.0
                mhs.append(mh)
                gv.append(-(glk if not glk > 0.0 else 0.0))
                hu[r_hi] = mh - ltl[r_hi]
                if presolve:
                    one, zero = ghk < -tie, glk > tie
                    lb[i] = 1.0 if one else 0.0
                    ub[i] = 0.0 if zero else 1.0
                    if one or zero:  # implied by the bounds that fixed the mode
                        hl[r_lo] = -inf
                        hu[r_hi] = inf
                else:
                    lb[i] = 0.0
                    ub[i] = 1.0
                i += 1
            gv += mhs
        else:
            for k in range(N):
                lb[o_de + k] = ub[o_de + k] = 0.0
            for kind in ("gap", "mode_e_lo", "mode_e_hi", "terminal"):
                for r in rows[kind]:
                    hl[r] = -inf
                    hu[r] = inf
        return gv

    def _safety_rows(self, v_mps: float, a_mps2: float, u_prev_mps2: float, dv0: int,
                     de0: int, presolve: bool, u_lo: list[float], u_hi: list[float],
                     hl: list[float], lb: list[float], ub: list[float], lt: np.ndarray,
                     Ls: np.ndarray | None, ltl: list[float]) -> tuple[list[float] | None, bool]:
        """The chance-set bound of the gap rows and the terminal row (reference active).

        Returns
        -------
        gap_dev : list of float or None
            The gap rows' largest position deficit over what they still contain, k = 1..N
            (the chance set's under ``gap_constraint = "chance"``; None: the events' box).
        terminal_off : bool
            No terminal row this tick (off, or implied by the bounds and dropped).
        """
        tight = None
        if self._chance:
            # d(k) >= 0 for the worst event sequence of the chance set: the gap rows' bound
            # is raised by the largest deficit of the predecessor's position
            tight = self._chance_bound.deficits(self._sigma.tolist())
            for k, r in enumerate(self._rows_list["gap"]):
                hl[r] += tight[k]
        if not self._terminal:
            return tight, True
        if presolve:
            ulo, uhi = u_lo, u_hi
        else:  # the same secant as with the presolve (the same row): its input bounds
            ulo, uhi = self._presolve(v_mps, a_mps2, u_prev_mps2, dv0, de0, True, True, lb,
                                      ub, lt, Ls)[:2]
        return tight, self._terminal_row(presolve, ulo, uhi, hl, ltl, tight)

    def _terminal_row(self, presolve: bool, ulo: list[float], uhi: list[float],
                      hl: list[float], ltl: list[float], tight: list[float] | None) -> bool:
        """The terminal safe-stopping row: d(N) + v_p,lo(N)^2 / (2 b_p) - (alpha w + beta)
        + s >= margin, ``alpha w + beta`` the secant of the ego's stopping distance over the
        interval of w = v(N) + (a(N) + b) / f on the presolved input box. Writes its bound and
        keeps its u coefficients (``_gu_term``, for the flat G write); returns True when the
        bounds imply it (dropped)."""
        N = self.N
        theta = self._theta
        r = self._r_term
        b = self._b_ego
        w0 = float(_dot(self._cw_t, theta)) + b / self._f  # w's part without the inputs
        wl = wh = w0
        for c, lo_, hi_ in zip(self._cw_u_list, ulo, uhi, strict=True):
            if c >= 0.0:
                wl += c * lo_
                wh += c * hi_
            else:
                wl += c * hi_
                wh += c * lo_
        alpha, beta = stop_secant(wl, wh, b)
        # L_term,u - alpha c_w,u on Python floats (the same product and difference)
        gu = [lt_ - alpha * c for lt_, c in zip(self._Lterm_u_list, self._cw_u_list,
                                                 strict=True)]
        self._gu_term = gu  # written into G with update()'s flat assignment
        # the predecessor's stopping distance from its lowest speed (mean - span std, >= 0)
        vpl = float(theta[self._i_mu_N]) - self._span * self._ref_std_N
        vpl = vpl if vpl > 0.0 else 0.0
        bound = (self.params.terminal_margin_m - ltl[r] + alpha * w0 + beta
                 - vpl * vpl / (2.0 * self._b_pred))
        if tight is not None:
            bound += tight[N - 1]
        hl[r] = bound
        if not presolve:
            return False
        low = 0.0
        for g, lo_, hi_ in zip(gu, ulo, uhi, strict=True):
            low += g * lo_ if g >= 0.0 else g * hi_
        if tight is None:  # the events' box (nominal reading)
            low -= (self._dsp_zero if self._sigma_zero
                    else float(_dot(self._dsp_last, self._sigma)))
        if low > bound:  # implied by the bounds
            hl[r] = -_INF
            return True
        return False

    def _soft_rows(self, x_hi: list[float], v_lo: list[float], v_hi: list[float],
                   ref_active: bool, presolve: bool, hl: list[float], lb: list[float],
                   ub: list[float], hu: list[float], gap_dev: list[float] | None = None,
                   terminal_off: bool = True) -> None:
        """Soft constraints whose rows the bounds already satisfy: rows dropped, slack fixed
        to 0 (with no row left its only term is its penalty, so 0 is its optimum).
        ``gap_dev``: the gap rows' position deficit (None: the events' spread);
        ``terminal_off``: no terminal row left on the gap slack."""
        inf = _INF
        if presolve:
            N = self.N
            rows = self._rows_list
            vmax = self.params.speed_max_mps
            r_slo, r_shi = rows["speed_lo"], rows["speed_hi"]
            sv_off = True
            for vlk, vhk, r_lo, r_hi in zip(v_lo[1:N + 1], v_hi[1:N + 1], r_slo, r_shi,
                                            strict=True):
                if vlk > 0.0:
                    hl[r_lo] = -inf
                else:
                    sv_off = False
                if vhk < vmax:
                    hu[r_hi] = inf
                else:
                    sv_off = False
            if ref_active:
                dmt = self._dm_mv(self._d_mean_map, self._theta).tolist()
                dss = (gap_dev if gap_dev is not None else self._ds_zero if self._sigma_zero
                       else self._ds_mv(self._d_spread_map, self._sigma).tolist())
                dcm = self._d_cm
                r_gap = rows["gap"]
                s_off = True
                for dm, ds, xh, vh, r in zip(dmt, dss, x_hi[1:N + 1], v_hi[1:N + 1], r_gap,
                                             strict=True):
                    if dm - ds - xh - dcm * vh > 0.0:
                        hl[r] = -inf
                    else:
                        s_off = False
                if not terminal_off:
                    s_off = False
            else:
                s_off = True
        else:
            sv_off = s_off = False
        lb[self.i_sv] = 0.0
        ub[self.i_sv] = 0.0 if sv_off else inf
        lb[self.i_s] = 0.0
        ub[self.i_s] = 0.0 if s_off else inf

    def _eb_comfort_rows(self, u_lo: list[float], u_hi: list[float], u_prev_mps2: float,
                         presolve: bool, hu: list[float], lb: list[float], ub: list[float],
                         ltl: list[float], gv: list[float]) -> None:
        """The EB rows (u = u_min in EB while moving) and the comfort rows' big-M values,
        appended to ``gv``."""
        prm = self.params
        N, ts = self.N, prm.step_s
        umin, umax = prm.input_min_mps2, prm.input_max_mps2
        o_de, o_dv = self._s_de.start, self._s_dv.start
        # -- emergency braking forces u = u_min: u(k) <= u_min + D_k (2 - delta_e - delta_v)
        dk = [x - umin for x in u_hi]
        gv += dk
        gv += dk
        for k, (r, d) in enumerate(zip(self._rows_list["eb"], dk, strict=True)):
            # with either mode fixed to 0 the row reads u(k) <= u_hi(k): implied
            hu[r] = (_INF if presolve and (ub[o_de + k] == 0.0 or ub[o_dv + k] == 0.0)
                     else umin + 2.0 * d - ltl[r])
        # -- comfort rows, relaxed by delta_e (big-M from the input bounds); while moving, EB
        # mode means u = u_min: the upper comfort bound then holds by itself, so it needs no
        # relaxation (exact, and a much tighter relaxation)
        tsmin, tsmax = ts * umin, ts * umax
        prev_hi = prev_lo = u_prev_mps2
        mdn = []
        for uhk, ulk, lbk in zip(u_hi, u_lo, lb[o_dv:o_dv + N], strict=True):
            y = tsmin - (umin - prev_hi)
            mdn.append(0.0 if 0.0 >= y else y)  # np.maximum(0.0, y)
            y = uhk - prev_lo - tsmax
            gv.append(-(0.0 if lbk == 1.0 or 0.0 >= y else y))
            prev_hi, prev_lo = uhk, ulk
        gv += mdn

    def _eb_hold_rows(self, u_hi: list[float], presolve: bool, hu: list[float],
                      ub: list[float], ltl: list[float], gv: list[float]) -> None:
        """EB never accelerates, also below the moving guard: u(k) <= M_k (1 - delta_e(k)),
        M_k = max(u_hi(k), 0); implied (dropped) where delta_e(k) is fixed to 0 or
        u_hi(k) <= 0. The big-M values are appended to ``gv``."""
        inf = _INF
        o_de = self._s_de.start
        for y, r, ubk in zip(u_hi, self._rows_list["eb_hold"], ub[o_de:o_de + self.N], strict=True):
            mk = y if y > 0.0 else 0.0
            gv.append(mk)
            hu[r] = inf if presolve and (ubk == 0.0 or mk == 0.0) else mk - ltl[r]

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
        c[iw] = self.params.prob_weight * self.neg_log_p[None, :]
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
