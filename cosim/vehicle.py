"""Longitudinal vehicle model: the exact plant (the truth) and the controllers' Euler model.

The truth is x' = v, v' = a, a' = f (u - a) with the input held over each control period.
It is integrated exactly (matrix exponential) over sub-steps of ``plant_step_s``; speed never
goes below zero: a vehicle that reaches standstill while braking stays stopped, with zero
acceleration, until its input turns positive.

A collision is a follower's true gap reaching 0. What it does is the plant's
``collision_action`` (:data:`COLLISION_ACTIONS`, the scenario key ``collision.action``):
``"ghost"`` counts it and the vehicles drive through each other (legacy); ``"stop"`` puts the
pair at rest in contact for the rest of the run (their inputs ignored); ``"end"`` freezes the
plant at the instant of the first collision (the engine then ends the run). Inside a sub-step
each vehicle's path is the cubic Hermite interpolant of its positions and speeds at both ends
(:class:`SubStepPaths`); the instant of contact is the first zero of the gap along those paths
(found by sampling and bisection), and the impact speed is the relative speed there.

The controllers use the paper's forward-Euler model instead (eq. fdss; that mismatch is
intended): x+ = x + t_s v, v+ = v + t_s a, a+ = a + t_s f (u - a). It is written once, here:
:func:`euler_matrices` (one step, s+ = A s + B u), :func:`euler_condensed` (the states over a
horizon as affine maps of the initial state and the inputs, for the MPCs), :func:`euler_rollout`
(one input sequence stepped through) and :func:`euler_positions` (positions from planned
speeds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

__all__ = ["PlantParams", "Plant", "SubStepPaths", "COLLISION_ACTIONS", "exact_discretisation",
           "euler_matrices", "euler_condensed", "euler_rollout", "euler_positions",
           "euler_positions_of_speeds"]

COLLISION_ACTIONS = ("stop", "end", "ghost")
"""What a collision does (the plant's ``collision_action``, the key ``collision.action``)."""


@dataclass(frozen=True, kw_only=True, slots=True)
class PlantParams:
    """Physical parameters of the (homogeneous) vehicles."""

    driveline_bandwidth_per_s: float = 10.0
    length_m: float = 5.0


def exact_discretisation(f_per_s: float, h_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of x' = v, v' = a, a' = f (u - a) over ``h_s``.

    Returns ``(Phi, Gamma)`` with state (x, v, a): s+ = Phi s + Gamma u.
    """
    m = np.zeros((4, 4))
    m[0, 1] = 1.0
    m[1, 2] = 1.0
    m[2, 2] = -f_per_s
    m[2, 3] = f_per_s
    e = expm(m * h_s)
    return e[:3, :3].copy(), e[:3, 3].copy()


def euler_matrices(t_s: float, f_per_s: float) -> tuple[np.ndarray, np.ndarray]:
    """One forward-Euler step of x' = v, v' = a, a' = f (u - a) over ``t_s``.

    Parameters
    ----------
    t_s : float
        Step (s).
    f_per_s : float
        Driveline bandwidth f (1/s).

    Returns
    -------
    A : ndarray, shape (3, 3)
        State matrix (state x, v, a): s+ = A s + B u.
    B : ndarray, shape (3,)
        Input vector.
    """
    A = np.array([[1.0, t_s, 0.0], [0.0, 1.0, t_s], [0.0, 0.0, 1.0 - t_s * f_per_s]])
    B = np.array([0.0, 0.0, t_s * f_per_s])
    return A, B


def euler_condensed(t_s: float, f_per_s: float,
                    horizon_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The Euler model's states over a horizon, condensed: s(k) = S0[k] s(0) + Su[k] u.

    Parameters
    ----------
    t_s : float
        Step (s).
    f_per_s : float
        Driveline bandwidth f (1/s).
    horizon_steps : int
        Horizon N (steps); the inputs are u(0..N-1).

    Returns
    -------
    S0 : ndarray, shape (N + 1, 3, 3)
        ``A^k`` (k = 0..N).
    Su : ndarray, shape (N + 1, 3, N)
        The inputs' effect: ``Su[k][:, j] = A^(k-1-j) B`` for j < k, zero otherwise.
    """
    A, B = euler_matrices(t_s, f_per_s)
    N = int(horizon_steps)
    Su = np.zeros((N + 1, 3, N))
    S0 = np.zeros((N + 1, 3, 3))
    S0[0] = np.eye(3)
    for k in range(N):
        S0[k + 1] = A @ S0[k]
        Su[k + 1] = A @ Su[k]
        Su[k + 1][:, k] += B
    return S0, Su


def euler_rollout(x_m: float, v_mps: float, a_mps2: float, u_mps2: np.ndarray, t_s: float,
                  f_per_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step the Euler model through the inputs ``u_mps2`` (k = 0..N-1) from (x, v, a).

    The speeds and accelerations step through v+ = v + t_s a, a+ = a + t_s f (u - a); the
    positions are :func:`euler_positions` of those speeds.

    Returns
    -------
    xs, vs, as_ : ndarray, shape (N,)
        Positions (m), speeds (m/s) and accelerations (m/s^2) at k = 1..N.
    """
    n = len(u_mps2)
    vs, as_ = np.empty(n), np.empty(n)
    v, a = float(v_mps), float(a_mps2)
    # a sequential recursion over a handful of steps: on Python floats (numpy scalars would make
    # every operation of the loop a numpy call)
    for k, u in enumerate(np.asarray(u_mps2, dtype=float).tolist()):
        v, a = v + t_s * a, a + t_s * f_per_s * (u - a)
        vs[k], as_[k] = v, a
    return euler_positions(x_m, v_mps, vs, t_s), vs, as_


def euler_positions(x0_m: float, v0_mps: float, plan_v_mps: np.ndarray,
                    t_s: float) -> np.ndarray:
    """The Euler model's positions at k = 1..N for planned speeds.

    Parameters
    ----------
    x0_m, v0_mps : float
        Position (m) and speed (m/s) at k = 0.
    plan_v_mps : ndarray, shape (N,), N >= 1
        The planned speeds at k = 1..N (m/s).
    t_s : float
        Step (s).

    Returns
    -------
    ndarray, shape (N,)
        x(k) = x(0) + t_s (v(0) + ... + v(k-1)), k = 1..N (m).
    """
    speeds = np.empty(len(plan_v_mps))  # v(0..N-1)
    speeds[0] = v0_mps
    speeds[1:] = plan_v_mps[:-1]
    return euler_positions_of_speeds(x0_m, speeds, t_s)


def euler_positions_of_speeds(x0_m: float, speeds_mps: np.ndarray, t_s: float) -> np.ndarray:
    """The Euler model's positions at k = 1..N for the speeds at k = 0..N-1.

    Parameters
    ----------
    x0_m : float
        Position at k = 0 (m).
    speeds_mps : ndarray, shape (N,)
        The speeds v(0..N-1) (m/s).
    t_s : float
        Step (s).

    Returns
    -------
    ndarray, shape (N,)
        x(k) = x(0) + t_s (v(0) + ... + v(k-1)), k = 1..N (m).
    """
    return x0_m + t_s * speeds_mps.cumsum()


def _hermite(x0: np.ndarray, v0: np.ndarray, x1: np.ndarray, v1: np.ndarray, h_s: float,
             th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and speed (m/s) at the fraction ``th`` of a step of ``h_s`` along the cubic
    Hermite interpolant of the end positions and speeds (exact for polynomial paths of degree
    <= 3, e.g. constant acceleration)."""
    t2 = th * th
    t3 = t2 * th
    dx = x1 - x0
    x = x0 + (3.0 * t2 - 2.0 * t3) * dx + h_s * ((t3 - 2.0 * t2 + th) * v0 + (t3 - t2) * v1)
    v = (6.0 * (th - t2) * dx) / h_s + (3.0 * t2 - 4.0 * th + 1.0) * v0 + (3.0 * t2 - 2.0 * th) * v1
    end = th >= 1.0
    return np.where(end, x1, x), np.where(end, v1, v)


class SubStepPaths:
    """Every vehicle's path inside one plant sub-step, for locating contacts.

    A vehicle's path is the cubic Hermite interpolant of its positions and speeds at the start
    and the end of the sub-step, until it comes to rest in a contact (:meth:`come_to_rest`);
    from then on it stays at its rest position with zero speed.

    Parameters
    ----------
    start, end : ndarray, shape (n, 3)
        The states (x, v, a) at the start and the end of the sub-step.
    step_s : float
        The sub-step (s).
    length_m : float
        Vehicle length l_v (m).
    """

    _BRACKETS = 16
    _BISECTIONS = 52

    def __init__(self, start: np.ndarray, end: np.ndarray, step_s: float, length_m: float):
        self.x0, self.v0 = start[:, 0], start[:, 1]
        self.x1, self.v1 = end[:, 0], end[:, 1]
        self.h_s = step_s
        self.length_m = length_m
        n = len(start)
        self.resting = np.zeros(n, dtype=bool)
        """Vehicles that came to rest during this sub-step."""
        self.rest_th = np.ones(n)
        """The fraction of the sub-step from which each resting vehicle is at rest."""
        self.rest_x_m = self.x1.copy()
        """Their rest positions (m)."""

    def at(self, j: np.ndarray, th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (m) and speeds (m/s) of vehicles ``j`` at fractions ``th`` (broadcast)."""
        j, th = np.broadcast_arrays(np.asarray(j), np.asarray(th, dtype=float))
        x, v = _hermite(self.x0[j], self.v0[j], self.x1[j], self.v1[j], self.h_s, th)
        rest = self.resting[j] & (th >= self.rest_th[j])
        return np.where(rest, self.rest_x_m[j], x), np.where(rest, 0.0, v)

    def end_gaps_m(self) -> np.ndarray:
        """The followers' gaps at the end of the sub-step (length n - 1)."""
        x, _ = self.at(np.arange(len(self.x0)), 1.0)
        return x[:-1] - x[1:] - self.length_m

    def gap_m(self, rear: np.ndarray, th: np.ndarray) -> np.ndarray:
        """Gaps of the followers ``rear`` at fractions ``th``."""
        rear, th = np.broadcast_arrays(np.asarray(rear), np.asarray(th, dtype=float))
        return self.at(rear - 1, th)[0] - self.at(rear, th)[0] - self.length_m

    def first_contact(self, rear: np.ndarray) -> np.ndarray:
        """For followers ``rear`` whose gap is positive at the start of the sub-step and <= 0 at
        its end: the first fraction of the sub-step at which the gap is <= 0 (to a relative
        precision of 2^-52 of the sub-step; the gap is <= 0 there)."""
        rear = np.asarray(rear)
        grid = np.arange(1, self._BRACKETS + 1) / self._BRACKETS
        closed = self.gap_m(rear[:, None], grid[None, :]) <= 0.0
        closed[:, -1] = True
        first = np.argmax(closed, axis=1)
        hi = grid[first]
        lo = np.where(first > 0, grid[first - 1], 0.0)
        for _ in range(self._BISECTIONS):
            mid = 0.5 * (lo + hi)
            shut = self.gap_m(rear, mid) <= 0.0
            hi = np.where(shut, mid, hi)
            lo = np.where(shut, lo, mid)
        return hi

    def come_to_rest(self, j: int, th: float, x_m: float) -> None:
        """Vehicle ``j`` is at rest at ``x_m`` from the fraction ``th`` on (unless it already
        was, from earlier in the sub-step)."""
        if self.resting[j] and self.rest_th[j] <= th:
            return
        self.resting[j] = True
        self.rest_th[j] = th
        self.rest_x_m[j] = x_m


class Plant:
    """The true states of all vehicles, advanced together (vectorised over vehicles).

    Parameters
    ----------
    x_m, v_mps, a_mps2 : array_like
        Initial positions, speeds and accelerations (one per vehicle).
    params : PlantParams
        Physical parameters.
    step_s : float
        Exact-integration step.
    collision_action : str
        What a collision does (:data:`COLLISION_ACTIONS`): ``"ghost"`` (counted, the vehicles
        drive through each other), ``"stop"`` (the pair comes to rest in contact and stays
        there, inputs ignored) or ``"end"`` (the plant freezes at the first collision and sets
        :attr:`ended_at_s`). See the module docstring and ``docs/model.md``.

    Attributes
    ----------
    min_gap_m : ndarray, shape (n,)
        Smallest true gap seen at the sub-steps (inf for the leader).
    collisions : ndarray, shape (n,)
        Collisions of each vehicle as the rear vehicle (gap onsets <= 0).
    collision_time_s : ndarray, shape (n,)
        Time in collision (gap <= 0; with ``"stop"``: in contact) at sub-step resolution.
    first_collision_s : ndarray, shape (n,)
        Instant of each vehicle's first collision as the rear vehicle (NaN: none).
    impact_speed_mps : ndarray, shape (n,)
        Largest relative speed (rear minus front) at the instant of contact over each
        vehicle's collisions as the rear vehicle (NaN: none).
    rest_since_s : ndarray, shape (n,)
        With ``"stop"``: the instant each vehicle came to rest in a collision (rear or front);
        NaN otherwise.
    ended_at_s : float or None
        With ``"end"``: the instant of the first collision, once it happened.
    """

    def __init__(self, x_m, v_mps, a_mps2, params: PlantParams, step_s: float, *,
                 collision_action: str = "ghost"):
        if collision_action not in COLLISION_ACTIONS:
            raise ValueError(f"collision_action = {collision_action!r}; allowed: "
                             + ", ".join(COLLISION_ACTIONS))
        self.state = np.stack([np.asarray(x_m, float), np.asarray(v_mps, float),
                               np.asarray(a_mps2, float)], axis=1)  # (n, 3)
        self.u_mps2 = np.zeros(len(self.state))
        self.params = params
        self.step_s = step_s
        self.collision_action = collision_action
        phi, gamma = exact_discretisation(params.driveline_bandwidth_per_s, step_s)
        self._phi_t = phi.T.copy()
        self._gamma = gamma
        n = len(self.state)
        self.min_gap_m = np.full(n, np.inf)
        self.collisions = np.zeros(n, dtype=np.int64)
        self.collision_time_s = np.zeros(n)
        self.first_collision_s = np.full(n, np.nan)
        self.impact_speed_mps = np.full(n, np.nan)
        self.rest_since_s = np.full(n, np.nan)
        self.ended_at_s: float | None = None
        self._in_collision = np.zeros(n, dtype=bool)
        self._at_rest = np.zeros(n, dtype=bool)
        self._steps = 0
        if collision_action == "ghost":
            self._track_gaps(None)
        else:
            self._initial_contacts()

    @property
    def x_m(self) -> np.ndarray:
        return self.state[:, 0]

    @property
    def v_mps(self) -> np.ndarray:
        return self.state[:, 1]

    @property
    def a_mps2(self) -> np.ndarray:
        return self.state[:, 2]

    @property
    def at_rest(self) -> np.ndarray:
        """Vehicles at rest after a collision (``"stop"``): the plant ignores their inputs."""
        return self._at_rest.copy()

    def gaps_m(self) -> np.ndarray:
        """True gaps d_n = x_{n-1} - x_n - l_v of the followers (length n - 1)."""
        x = self.state[:, 0]
        return x[:-1] - x[1:] - self.params.length_m

    def step(self) -> None:
        """Advance every vehicle by one plant step with the held inputs (nothing once the
        plant has ended, ``"end"``)."""
        if self.ended_at_s is not None:
            return
        s = self.state
        new = s @ self._phi_t + self.u_mps2[:, None] * self._gamma
        v_new = new[:, 1]
        neg = v_new < 0.0
        if neg.any():
            # Reached standstill inside the step: stop at the zero crossing (speed assumed
            # linear over the step, error O(h^2 jerk)), stay stopped with zero acceleration.
            v0 = s[neg, 1]
            frac = np.where(v0 > 0.0, v0 / np.maximum(v0 - v_new[neg], 1e-300), 0.0)
            new[neg, 0] = s[neg, 0] + 0.5 * v0 * frac * self.step_s
            new[neg, 1] = 0.0
            new[neg, 2] = 0.0
        if self.collision_action == "ghost":
            self.state = new
            self._track_gaps(s)
        elif self.collision_action == "stop":
            self._step_stop(s, new)
        else:
            self._step_end(s, new)
        self._steps += 1

    # -- collisions --------------------------------------------------------------------------

    def _note_contact(self, rear: np.ndarray, t_s: np.ndarray, dv_mps: np.ndarray) -> None:
        """First-collision instants and impact speeds of the followers ``rear``."""
        first = self.first_collision_s
        first[rear] = np.where(np.isnan(first[rear]), t_s, first[rear])
        self.impact_speed_mps[rear] = np.fmax(self.impact_speed_mps[rear], dv_mps)

    def _track_gaps(self, prev: np.ndarray | None) -> None:
        """``"ghost"``: count onsets of gap <= 0, time in collision and the minimum gap at the
        sub-steps; the instant and relative speed of each onset along the sub-step's paths."""
        gaps = self.gaps_m()
        np.minimum(self.min_gap_m[1:], gaps, out=self.min_gap_m[1:])
        hit = gaps <= 0.0
        onset = hit & ~self._in_collision[1:]
        self.collisions[1:] += onset
        self.collision_time_s[1:] += hit * self.step_s
        self._in_collision[1:] = hit
        if onset.any():
            rear = np.flatnonzero(onset) + 1
            if prev is None:  # at t = 0
                v = self.state[:, 1]
                self._note_contact(rear, np.zeros(len(rear)), v[rear] - v[rear - 1])
                return
            paths = SubStepPaths(prev, self.state, self.step_s, self.params.length_m)
            th = paths.first_contact(rear)
            v_rear = paths.at(rear, th)[1]
            v_front = paths.at(rear - 1, th)[1]
            self._note_contact(rear, (self._steps + th) * self.step_s, v_rear - v_front)

    def _contact(self, rear: int, t_s: float, dv_mps: float) -> None:
        """Book one collision of follower ``rear`` (``"stop"`` / ``"end"``)."""
        self.collisions[rear] += 1
        self._in_collision[rear] = True
        self.min_gap_m[rear] = min(self.min_gap_m[rear], 0.0)
        self._note_contact(np.array([rear]), np.array([t_s]), np.array([dv_mps]))

    def _initial_contacts(self) -> None:
        """``"stop"`` / ``"end"``: gaps already <= 0 at t = 0 are contacts at t = 0."""
        L = self.params.length_m
        s = self.state
        for r in range(1, len(s)):
            gap = s[r - 1, 0] - s[r, 0] - L
            self.min_gap_m[r] = min(self.min_gap_m[r], gap)
            if gap > 0.0:
                continue
            self._contact(r, 0.0, float(s[r, 1] - s[r - 1, 1]))
            if self.collision_action == "end":
                self.ended_at_s = 0.0
                return
            s[r, 0] = s[r - 1, 0] - L
            s[r - 1:r + 1, 1:] = 0.0
            self._at_rest[r - 1:r + 1] = True
            self.rest_since_s[r - 1:r + 1] = np.where(
                np.isnan(self.rest_since_s[r - 1:r + 1]), 0.0, self.rest_since_s[r - 1:r + 1])

    def _step_stop(self, s: np.ndarray, new: np.ndarray) -> None:
        """``"stop"``: contacts in time order; each puts its pair at rest in contact."""
        rest = self._at_rest
        if rest.any():
            new[rest] = s[rest]  # at rest: position held, v = a = 0, the input ignored
        contact = self._in_collision
        h, L = self.step_s, self.params.length_m
        paths = None
        end_gaps = new[:-1, 0] - new[1:, 0] - L
        while True:
            onset = (end_gaps <= 0.0) & ~contact[1:]
            if not onset.any():
                break
            rear = np.flatnonzero(onset) + 1
            if paths is None:
                paths = SubStepPaths(s, new, h, L)
            th = paths.first_contact(rear)
            k = int(np.argmin(th))
            r, tk = int(rear[k]), float(th[k])
            x_front, v_front = paths.at(np.array([r - 1]), tk)
            v_rear = paths.at(np.array([r]), tk)[1]
            paths.come_to_rest(r - 1, tk, float(x_front[0]))
            paths.resting[r] = True
            paths.rest_th[r] = min(paths.rest_th[r], tk)
            paths.rest_x_m[r] = paths.rest_x_m[r - 1] - L  # in contact: gap 0
            t_s = (self._steps + tk) * h
            self._contact(r, t_s, float(v_rear[0] - v_front[0]))
            for j in (r - 1, r):
                if np.isnan(self.rest_since_s[j]):
                    self.rest_since_s[j] = t_s
            end_gaps = paths.end_gaps_m()
        self.state = new
        if paths is not None:  # contacts moved vehicles to their rest positions
            now = paths.resting
            new[now, 0] = paths.rest_x_m[now]
            new[now, 1:] = 0.0
            self._at_rest |= now
            end_gaps = self.gaps_m()
        # (without a contact the end gaps are the gaps of the new state)
        np.minimum(self.min_gap_m[1:], end_gaps, out=self.min_gap_m[1:])
        if contact.any():  # time in contact accrues only while some pair is in contact
            self.collision_time_s[1:] += contact[1:] * h

    def _step_end(self, s: np.ndarray, new: np.ndarray) -> None:
        """``"end"``: at the first collision, freeze every vehicle at that instant."""
        h, L = self.step_s, self.params.length_m
        self.state = new
        gaps = self.gaps_m()
        hit = gaps <= 0.0
        if hit.any():
            rear = np.flatnonzero(hit) + 1
            paths = SubStepPaths(s, new, h, L)
            th = paths.first_contact(rear)
            k = int(np.argmin(th))
            r, tk = int(rear[k]), float(th[k])
            every = np.arange(len(s))
            x, v = paths.at(every, tk)
            a = s[:, 2] + tk * (new[:, 2] - s[:, 2])
            x[r] = x[r - 1] - L  # in contact: gap 0
            self.state = np.stack([x, np.maximum(v, 0.0), a], axis=1)
            t_s = (self._steps + tk) * h
            self._contact(r, t_s, float(v[r] - v[r - 1]))
            self.ended_at_s = t_s
            gaps = self.gaps_m()  # the state frozen at the contact
        np.minimum(self.min_gap_m[1:], gaps, out=self.min_gap_m[1:])
