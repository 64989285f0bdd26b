"""The linear CACC baseline of Ploeg et al. (2011), the controller Plexe calls PLOEG.

In continuous time, with e = d - (d_s + h v) the spacing error to the predecessor and u_p the
predecessor's input (communicated),

    h u' = -u + kp e + kd e' + u_p,   e' = (v_p - v) - h a,

discretised here with the control period t_s (as Plexe does with its simulation step):
u(k) = u(k-1) + (t_s / h) (-u(k-1) + kp e + kd e' + u_p), clipped to the input bounds.

The predecessor is known only through packets: by default (``use_beliefs = false``) the last
packet's values are held (its speed, acceleration and input; its position dead-reckoned with its
speed over the packet's age). With ``use_beliefs = true`` the controller uses the same belief as
the MPC (the shared plan when fresh, the GP forecast on timeout), for the feed-forward too: u_p
is the input the belief's accelerations imply now (``a(1) = a(0) + t_s f (u - a(0))`` solved
for u: the plan's input at the packet's age, or the GP forecast's), not the last packet's.
(Before 2026-12-23 u_p was the last packet's input in both modes; with the range sensor, which
replaces the belief's gap and speed, ``use_beliefs`` then changed nothing.)

If the immediate predecessor is not an in-neighbor, the nearest heard predecessor p is used
with the unheard vehicles between assumed to drive at the ego's speed (spacing
(n - p)(d_s + l_v + h v)). A follower that hears no predecessor holds its speed (u = 0).

With the onboard range sensor (``sensor.model = "range"``), the immediate predecessor's belief
is re-anchored at the measured gap and speed (Ploeg's CACC measures them with a radar and takes
only u_p from the packets). The feed-forward u_p needs packets, so the controller follows the
nearest *heard* predecessor (as above); only when it hears none does it follow the radar alone
(a sensor-only belief: u_p = 0, plain ACC).

The controller reports the paper's EB status from its belief (gap error + d_under <= 0 while
moving faster than the guard speed 2 |a_min| t_s); it never changes its input because of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..schema import ConfigError
from ..vehicle import euler_rollout
from .base import Command, Observation

__all__ = ["LinearParams", "PloegController", "make_linear"]

_FORECASTS = ("plan", "gp")
"""Belief sources that forecast the sender (its input now is read off their accelerations)."""


@dataclass(frozen=True, kw_only=True, slots=True)
class LinearParams:
    kp: float = 0.2
    kd: float = 0.7
    headway_s: float = 0.6
    platoon_headway_s: float = 0.6
    standstill_m: float = 2.0
    length_m: float = 5.0
    eb_threshold_m: float = 0.5
    input_min_mps2: float = -4.0
    input_max_mps2: float = 3.0
    accel_min_mps2: float = -4.0
    step_s: float = 0.1
    driveline_bandwidth_per_s: float = 10.0
    horizon_steps: int = 7
    use_beliefs: bool = False


class PloegController:
    """Ploeg's CACC for follower ``vehicle`` (see the module docstring)."""

    def __init__(self, params: LinearParams, vehicle: int, in_neighbors: tuple[int, ...]):
        self.p = params
        self.belief_mode = "predict" if params.use_beliefs else "hold"
        self.vehicle = vehicle
        self.preds = sorted((i for i in in_neighbors if i < vehicle), reverse=True)
        self._guard_mps = 2.0 * abs(params.accel_min_mps2) * params.step_s

    def _reference(self, beliefs) -> int | None:
        """The nearest predecessor heard through packets, else one known by the sensor."""
        sensed = None
        for i in self.preds:
            b = beliefs.get(i)
            if b is not None:
                if b.source != "sensor":
                    return i
                sensed = i if sensed is None else sensed
        return sensed

    def tick(self, obs: Observation) -> Command:
        p = self.p
        pred = self._reference(obs.beliefs)
        n_ahead = 0 if pred is None else self.vehicle - pred
        eb = False
        if pred is None:
            u = 0.0
        else:
            b = obs.beliefs[pred]
            h = p.headway_s
            # a handful of scalars: Python floats
            d = float(b.x_m[0]) - obs.x_m - n_ahead * p.length_m
            e = d - n_ahead * (p.standstill_m + h * obs.v_mps)
            e_dot = (float(b.v_mps[0]) - obs.v_mps) - n_ahead * h * obs.a_mps2
            u_p = float(b.u_mps2)
            if not math.isfinite(u_p) or (self.belief_mode == "predict"
                                          and b.source in _FORECASTS):
                # the input the belief predicts now: the driveline's a(1) = a(0) + t_s f
                # (u - a(0)) solved for u
                a0 = float(b.a_mps2[0])
                a1 = float(b.a_mps2[1]) if len(b.a_mps2) > 1 else a0
                u_p = a0 + (a1 - a0) / (p.step_s * p.driveline_bandwidth_per_s)
            u = obs.u_prev_mps2 + (p.step_s / h) * (-obs.u_prev_mps2 + p.kp * e
                                                     + p.kd * e_dot + u_p)
            gap_error = d - n_ahead * (p.standstill_m + p.platoon_headway_s * obs.v_mps)
            eb = (gap_error + p.eb_threshold_m <= 0.0) and obs.v_mps > self._guard_mps
        u = min(max(u, p.input_min_mps2), p.input_max_mps2)
        xs, vs, as_ = euler_rollout(obs.x_m, obs.v_mps, obs.a_mps2,
                                    np.full(p.horizon_steps, u), p.step_s,
                                    p.driveline_bandwidth_per_s)
        return Command(u, vs, as_, xs, eb=eb)


def make_linear(scenario, vehicle: int, in_neighbors: tuple[int, ...]) -> PloegController:
    """The baseline for ``vehicle`` from a :class:`~cosim.config.Scenario`."""
    lc = scenario.controller.linear
    pl = scenario.platoon
    h = pl.headway_s if lc.headway_s == -1.0 else lc.headway_s
    if h <= 0.0:
        raise ConfigError("controller.linear: the baseline needs a headway > 0 (set "
                          "controller.linear.headway_s or platoon.headway_s)",
                          "controller.linear.headway_s")
    params = LinearParams(kp=lc.kp, kd=lc.kd, headway_s=h, platoon_headway_s=pl.headway_s,
                          standstill_m=pl.standstill_m, length_m=pl.length_m,
                          eb_threshold_m=pl.eb_threshold_m, input_min_mps2=pl.input_min_mps2,
                          input_max_mps2=pl.input_max_mps2, accel_min_mps2=pl.accel_min_mps2,
                          step_s=scenario.timing.control_period_s,
                          driveline_bandwidth_per_s=pl.driveline_bandwidth_per_s,
                          horizon_steps=scenario.controller.horizon_steps,
                          use_beliefs=lc.use_beliefs)
    return PloegController(params, vehicle, in_neighbors)
