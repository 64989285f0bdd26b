"""A follower's state estimates of the vehicles it knows: packets and range readings fused.

Every vehicle a follower knows of gets a :class:`~cosim.estimation.kalman.Track`:

* a **packet** is the sender's exact state at its generation time (design decision 2: a vehicle
  measures its own state exactly; a small noise, ``estimation.packet_*_std``, keeps the update
  well posed), fused at that time even when it arrives late, with the packet's forecast
  (:class:`PacketForecast`: its shared plan's accelerations, then its GP's mean; the GP's
  variance beyond the plan) as the input and extra process noise of the predictions after it;
* a **range reading** of the vehicle directly ahead measures its position and speed (the gap
  plus the ego's own position and length, the range rate plus the ego's speed) with the
  sensor's noise, at the time the reading was taken.

A vehicle known only through packets has the same track in every receiver that holds the same
newest packet: :class:`PacketEstimates` computes it once per (packet, instant) for the platoon.
"""

from __future__ import annotations

import math

import numpy as np

from .kalman import US_PER_S, Forecast, Gaussian, Track, predict

__all__ = ["PacketForecast", "PacketEstimates", "packet_state_cov"]


class PacketForecast(Forecast):
    """What a packet forecasts of its sender, on the grid of its plan's steps.

    The acceleration follows the shared plan (``plan_a_mps2`` at ``plan_t + k t_s``), then the
    forward differences of the GP mean (the plan's last speed held without a GP); the speed
    variance is 0 over the plan (a shared plan is taken as certain) and the GP's predictive
    variance after it. The GP part is computed once, on first use (a packet whose plan covers
    the time asked never evaluates its GP).

    Parameters
    ----------
    pkt : cosim.network.beacon.Beacon
        The packet.
    gp_model : callable
        ``gp_model(pkt)`` -> the packet's GP model or None (:meth:`cosim.predict.Predictor.
        gp_model`).
    horizon_s : float
        How far after the plan's start the GP part is tabulated (held beyond).
    """

    __slots__ = ("_pkt", "_gp_model", "_t0_us", "_step_us", "_plan_a", "_n_plan", "_horizon_s",
                 "_gp_a", "_gp_var")

    def __init__(self, pkt, gp_model, horizon_s: float = 3.0):
        self._pkt = pkt
        self._gp_model = gp_model
        self._t0_us = int(pkt.plan_t_us)
        self._step_us = int(round(pkt.plan_step_s * US_PER_S))
        self._plan_a = np.asarray(pkt.plan_a_mps2, dtype=float)
        self._n_plan = len(self._plan_a)
        self._horizon_s = float(horizon_s)
        self._gp_a: np.ndarray | None = None
        self._gp_var: np.ndarray | None = None

    def _index(self, t_us: int) -> float:
        return (t_us - self._t0_us) / self._step_us

    def _gp_tables(self) -> tuple[np.ndarray, np.ndarray]:
        if self._gp_a is None:
            n = int(math.ceil(self._horizon_s * US_PER_S / self._step_us)) + 1
            model = self._gp_model(self._pkt)
            k = np.arange(max(n, self._n_plan + 1), dtype=float)
            if model is None:
                self._gp_a = np.zeros(len(k))
                self._gp_var = np.zeros(len(k))
            else:
                mean, std = model.predict(k * self._pkt.plan_step_s)
                a = np.empty(len(k))
                a[:-1] = np.diff(mean) / self._pkt.plan_step_s
                a[-1] = a[-2]
                self._gp_a = a
                self._gp_var = std * std
        return self._gp_a, self._gp_var

    def accel(self, t_us: int) -> float:
        j = self._index(t_us)
        if j < self._n_plan - 1:
            return float(np.interp(j, np.arange(self._n_plan), self._plan_a))
        a, _ = self._gp_tables()
        return float(np.interp(j, np.arange(len(a)), a))

    def covers(self, t_us: int) -> bool:
        """Over the shared plan's steps."""
        return self._index(t_us) <= self._n_plan - 1

    def speed_var(self, t_us: int) -> float:
        j = self._index(t_us)
        if j <= self._n_plan - 1:
            return 0.0
        _, var = self._gp_tables()
        return float(np.interp(j, np.arange(len(var)), var))


def packet_state_cov(position_std_m: float, speed_std_mps: float,
                     accel_std_mps2: float) -> np.ndarray:
    """The noise covariance of a packet's state (diagonal)."""
    return np.diag([position_std_m**2, speed_std_mps**2, accel_std_mps2**2])


class PacketEstimates:
    """The platoon's shared estimates of vehicles known through packets only.

    The estimate from a packet at an instant is the packet's state fused into an empty track and
    predicted to the instant: the same for every receiver holding that packet, so it is
    computed once per (sender, packet, instant).

    Parameters
    ----------
    jerk_psd, jerk_psd_unknown : float
        The tracks' unknown-jerk power spectral density (m^2/s^5) with and without a forecast
        covering the interval (:class:`~cosim.estimation.kalman.Track`).
    packet_cov : ndarray, shape (3, 3)
        A packet's state noise covariance.
    accel_bounds : (float, float)
        The vehicles' acceleration limits.
    forecast : callable
        ``forecast(pkt)`` -> the packet's :class:`PacketForecast` (shared with the tracks).
    """

    def __init__(self, jerk_psd: float, packet_cov: np.ndarray,
                 accel_bounds: tuple[float, float], forecast,
                 jerk_psd_unknown: float | None = None):
        self.jerk_psd = float(jerk_psd)
        self.jerk_psd_unknown = float(jerk_psd if jerk_psd_unknown is None else jerk_psd_unknown)
        self.packet_cov = np.asarray(packet_cov, dtype=float)
        self.accel_bounds = accel_bounds
        self.forecast = forecast
        self._now_us = -1
        self._cache: dict[tuple[int, int], Gaussian] = {}

    def estimate(self, pkt, now_us: int) -> Gaussian:
        """The estimate of ``pkt.sender`` at ``now_us`` from its packet ``pkt`` alone."""
        if now_us != self._now_us:
            self._cache.clear()
            self._now_us = now_us
        key = (pkt.sender, pkt.seq)
        g = self._cache.get(key)
        if g is None:
            g0 = Gaussian.of([pkt.x_m, pkt.v_mps, pkt.a_mps2], self.packet_cov)
            fc = self.forecast(pkt)
            dt = (now_us - pkt.t_gen_us) / US_PER_S
            if dt > 0.0:
                jerk = (fc.accel(now_us) - fc.accel(pkt.t_gen_us)) / dt
                dvar = max(fc.speed_var(now_us) - fc.speed_var(pkt.t_gen_us), 0.0)
                q = self.jerk_psd if fc.covers(now_us) else self.jerk_psd_unknown
                g0 = predict(g0, dt, q, jerk_in=jerk, speed_var=dvar,
                             accel_bounds=self.accel_bounds)
            g = g0
            self._cache[key] = g
        return g

    def new_track(self, history_s: float) -> Track:
        """An empty track with these settings (for a vehicle the follower also measures)."""
        return Track(self.jerk_psd, self.accel_bounds, history_s, self.jerk_psd_unknown)
