"""Realistic follower-MPC instances shared by the MPC tests and the benchmark.

States come from the paper's scenario: a predecessor braking at -4 m/s^2 from 27 m/s, GP-like
forecast std growing over the horizon (0.1..1.5 m/s), gaps near and below the
emergency-braking threshold, standstill, fresh plans vs GP beliefs, r = 1 and r = 9.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cosim.control.base import Belief
from cosim.control.mld import FollowerMLD, MLDParams

__all__ = ["Case", "random_case", "apply_case", "build_mld"]


@dataclass(frozen=True)
class Case:
    """One tick of one follower: its id, in-neighbours, own state and beliefs."""

    vehicle: int
    in_neighbors: tuple[int, ...]
    x_m: float
    v_mps: float
    a_mps2: float
    u_prev_mps2: float
    beliefs: dict[int, Belief]


def _belief(sender: int, source: str, x0: float, v: np.ndarray, std: np.ndarray,
            ts: float) -> Belief:
    x = x0 + ts * np.r_[0.0, np.cumsum(v[:-1])]
    a = np.r_[np.diff(v) / ts, 0.0]
    return Belief.create(sender, source, 0.1 if source == "plan" else 0.3, x, v, std, a)


def random_case(rng: np.random.Generator, params: MLDParams | None = None, *,
                events: bool | None = None, r: int | None = None,
                vehicle: int | None = None) -> Case:
    """Draw one realistic tick.

    Parameters
    ----------
    rng : numpy.random.Generator
    params : MLDParams
    events : bool or None
        Force the reference predecessor's belief to be a GP forecast (True) or a fresh plan
        (False); None: GP with probability 0.7.
    r : int or None
        Look-ahead depth (1 or 9 when None, equally likely).
    vehicle : int or None
        The ego's id (1..9 when None).
    """
    params = params if params is not None else MLDParams()
    N, ts = params.horizon_steps, params.step_s
    tau, ds, lv = params.headway_s, params.standstill_m, params.length_m
    n = int(vehicle if vehicle is not None else rng.integers(1, 10))
    r = int(r if r is not None else rng.choice([1, 9]))
    neigh = tuple(range(max(0, n - r), n))
    kind = rng.choice(["cruise", "braking", "slow", "standstill", "eb"], p=[.2, .35, .15, .1, .2])
    if kind == "cruise":
        v0 = 27.0 + rng.normal(0, 0.5)
        a0 = rng.normal(0, 0.3)
        decel = rng.choice([0.0, -4.0], p=[0.6, 0.4])
    elif kind == "braking":
        v0 = rng.uniform(2.0, 27.0)
        a0 = rng.uniform(-4.0, -1.0)
        decel = -4.0
    elif kind == "slow":
        v0 = rng.uniform(0.0, 3.0)
        a0 = rng.uniform(-2.0, 0.5)
        decel = rng.choice([0.0, -4.0])
    elif kind == "standstill":
        v0 = 0.0
        a0 = 0.0
        decel = -4.0
    else:
        v0 = rng.uniform(5.0, 27.0)
        a0 = rng.uniform(-4.0, 0.0)
        decel = -4.0
    v0 = float(min(max(v0, 0.0), params.speed_max_mps))
    a0 = float(max(a0, -v0 / ts)) if v0 < 1.0 else float(a0)
    u_prev = float(np.clip(a0 + rng.normal(0, 0.3), params.input_min_mps2,
                           params.input_max_mps2))
    if kind == "eb":
        gap_err = rng.uniform(-3.0, 0.0)
    elif kind == "standstill":
        gap_err = rng.uniform(-1.0, 0.5)
    else:
        gap_err = rng.choice([rng.uniform(-1.0, 0.0), rng.uniform(-0.5, 2.0)])
    if events is None:
        events = bool(rng.random() < 0.7)
    x_ego = float(rng.uniform(0.0, 1000.0))
    beliefs: dict[int, Belief] = {}
    k = np.arange(N + 1)
    x_ahead = x_ego
    v_ahead = v0
    for j in range(n - 1, max(-1, n - r - 1), -1):
        vj0 = max(0.0, v_ahead + rng.normal(0.0, 0.7) + (0.5 if kind == "eb" else 0.0))
        if kind == "standstill":
            vj0 = 0.0
        gap = tau * v_ahead + ds + (gap_err if j == n - 1 else rng.normal(0.0, 0.5))
        x_ahead = x_ahead + lv + max(gap, 0.3)
        v = np.maximum(vj0 + decel * ts * k, 0.0)
        if j == n - 1 and events:
            std = np.linspace(0.1, 1.5, N + 1) * rng.uniform(0.5, 1.0)
            src = "gp"
        else:
            std = np.zeros(N + 1)
            src = "plan"
        beliefs[j] = _belief(j, src, x_ahead, v, std, ts)
        v_ahead = vj0
    return Case(vehicle=n, in_neighbors=neigh, x_m=x_ego, v_mps=v0, a_mps2=a0,
                u_prev_mps2=u_prev, beliefs=beliefs)


def build_mld(case: Case, params: MLDParams, cache: dict | None = None) -> FollowerMLD:
    """The (cached) FollowerMLD for a case's vehicle and in-neighbours."""
    key = (case.vehicle, case.in_neighbors, params)
    if cache is not None and key in cache:
        return cache[key]
    mld = FollowerMLD(case.vehicle, case.in_neighbors, params)
    if cache is not None:
        cache[key] = mld
    return mld


def apply_case(mld: FollowerMLD, case: Case):
    """Write a case into its MLD (returns the TickData)."""
    return mld.update(case.v_mps, case.a_mps2, case.u_prev_mps2, case.x_m, case.beliefs)
