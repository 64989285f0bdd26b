"""Longitudinal vehicle model: the exact plant (the truth) and its limits.

The truth is x' = v, v' = a, a' = f (u - a) with the input held over each control period.
It is integrated exactly (matrix exponential) over sub-steps of ``plant_step_s``; speed never
goes below zero: a vehicle that reaches standstill while braking stays stopped, with zero
acceleration, until its input turns positive. The controllers use the paper's forward-Euler
model instead (:func:`cosim.control.base.euler_rollout`); that mismatch is intended.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

__all__ = ["PlantParams", "Plant", "exact_discretisation"]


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
    """

    def __init__(self, x_m, v_mps, a_mps2, params: PlantParams, step_s: float):
        self.state = np.stack([np.asarray(x_m, float), np.asarray(v_mps, float),
                               np.asarray(a_mps2, float)], axis=1)  # (n, 3)
        self.u_mps2 = np.zeros(len(self.state))
        self.params = params
        self.step_s = step_s
        phi, gamma = exact_discretisation(params.driveline_bandwidth_per_s, step_s)
        self._phi_t = phi.T.copy()
        self._gamma = gamma
        n = len(self.state)
        self.min_gap_m = np.full(n, np.inf)
        self.collisions = np.zeros(n, dtype=np.int64)
        self.collision_time_s = np.zeros(n)
        self._in_collision = np.zeros(n, dtype=bool)
        self._track_gaps()

    @property
    def x_m(self) -> np.ndarray:
        return self.state[:, 0]

    @property
    def v_mps(self) -> np.ndarray:
        return self.state[:, 1]

    @property
    def a_mps2(self) -> np.ndarray:
        return self.state[:, 2]

    def gaps_m(self) -> np.ndarray:
        """True gaps d_n = x_{n-1} - x_n - l_v of the followers (length n - 1)."""
        x = self.state[:, 0]
        return x[:-1] - x[1:] - self.params.length_m

    def step(self) -> None:
        """Advance every vehicle by one plant step with the held inputs."""
        s = self.state
        new = s @ self._phi_t + np.outer(self.u_mps2, self._gamma)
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
        self.state = new
        self._track_gaps()

    def _track_gaps(self) -> None:
        gaps = self.gaps_m()
        np.minimum(self.min_gap_m[1:], gaps, out=self.min_gap_m[1:])
        hit = gaps <= 0.0
        onset = hit & ~self._in_collision[1:]
        self.collisions[1:] += onset
        self.collision_time_s[1:] += hit * self.step_s
        self._in_collision[1:] = hit
