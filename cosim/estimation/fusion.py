"""One follower's beliefs with their state uncertainty: the packets' forecasts re-anchored at the
filtered states, and planned against the lower confidence bound of every position.

:class:`Fusion` takes the beliefs the :class:`~cosim.predict.Predictor` builds from the newest
packets (their shape over the horizon: the shared plan, the GP forecast, or the held state)
and the follower's range readings, and returns the beliefs the controller plans with:

* the immediate predecessor, when the follower measures it, has its own
  :class:`~cosim.estimation.kalman.Track` fusing every range reading and every packet from it
  (each at its own time, a late packet re-fused before the readings after it); its belief is
  the packet's forecast re-anchored at the filtered state now;
* every other vehicle (and the predecessor without a sensor) is estimated from its newest
  packet alone (:class:`~cosim.estimation.tracks.PacketEstimates`, shared by the platoon); its
  belief keeps the forecast's mean and takes the estimate's uncertainty;
* **the margin**: every belief's positions are moved back by ``z`` position standard deviations
  of the estimate now (``z`` = ``estimation.margin_sigma``, by default the standard normal
  quantile of ``1 - controller.smpc.chance_level_per_step``: 2.33), and the speed's standard
  deviation now is the estimate's, so that the gap rows, the safe-stopping check (from the
  speed's lower bound, mean minus the event span times its std) and the EB mode all read the
  lower confidence bound of the gap: a follower keeps a larger gap as its estimate of the
  vehicle ahead degrades, and plans against the worst case the estimate allows;
* **no ghosts**: a vehicle other than the immediate predecessor whose newest packet is older
  than ``estimation.max_packet_age_s`` is dropped from the beliefs (it no longer pulls the
  follower through the spacing cost); the predecessor is kept, with its uncertainty.
"""

from __future__ import annotations

import math

import numpy as np

from ..control.base import Belief
from .kalman import Track
from .tracks import PacketEstimates, PacketForecast

__all__ = ["Fusion", "make_fusions", "margin_sigma"]


class Fusion:
    """One follower's fused beliefs (see the module docstring).

    Parameters
    ----------
    vehicle : int
        The follower's id (its predecessor is ``vehicle - 1``).
    shared : PacketEstimates
        The platoon's packet-only estimates (their settings are the tracks' too).
    predictor : cosim.predict.Predictor
        The platoon's predictor (re-anchoring, sensed-only beliefs, the packets' GPs).
    reading_cov : ndarray, shape (2, 2) or None
        The range readings' noise covariance (position, speed); None: no range sensor.
    margin_sigma : float
        ``z``: positions move back by ``z`` standard deviations.
    max_packet_age_s : float
        Beyond this age a packet no longer makes a belief (except the predecessor's).
    history_s : float
        How far back a late packet is fused at its own time.
    """

    def __init__(self, vehicle: int, shared: PacketEstimates, predictor,
                 reading_cov: np.ndarray | None, margin_sigma: float, max_packet_age_s: float,
                 history_s: float = 2.0):
        self.vehicle = int(vehicle)
        self.pred = self.vehicle - 1
        self.shared = shared
        self.predictor = predictor
        self.reading_cov = None if reading_cov is None else np.asarray(reading_cov, float)
        self.z = float(margin_sigma)
        self.max_age_us = int(round(max_packet_age_s * 1_000_000))
        self.track: Track | None = (shared.new_track(history_s) if reading_cov is not None
                                    else None)
        self._fused: tuple[int, int] | None = None  # (seq, t_gen) of the newest packet fused
        self._last_reading_us = -1
        self.brake_mps2 = -float(shared.accel_bounds[0])

    def observe_reading(self, t_us: int, x_m: float, v_mps: float) -> None:
        """A range reading of the predecessor taken at ``t_us`` (absolute position and speed of
        its rear bumper); a reading already fused is ignored."""
        if self.track is None or t_us <= self._last_reading_us:
            return
        self._last_reading_us = int(t_us)
        self.track.add_reading(int(t_us), (x_m, v_mps), self.reading_cov)

    def _observe_packet(self, pkt) -> None:
        key = (pkt.seq, pkt.t_gen_us)
        if key != self._fused:
            self._fused = key
            self.track.add_packet(pkt.t_gen_us, (pkt.x_m, pkt.v_mps, pkt.a_mps2),
                                  self.shared.packet_cov, self.shared.forecast(pkt))

    def _bounded(self, x: float, v: float, g, x_last: float, v_last: float,
                 age_s: float) -> tuple[float, float]:
        """The position's lower bound ``x - z sigma_x`` and the speed's std, bounded by what the
        vehicle can have done since its last measurement (the lower bounds ``x_last``,
        ``v_last`` of that estimate, ``age_s`` ago): braking at its limit from there, it is at
        least at the end of that path (it does not reverse), and the speed's std is at most
        what reaches down to that path's speed in ``z`` deviations. Without the bound, a
        vehicle unseen for long would have a confidence set of hundreds of metres."""
        b = self.brake_mps2
        if v_last <= 0.0:
            x_floor, v_floor = x_last, 0.0
        elif age_s >= v_last / b:
            x_floor, v_floor = x_last + 0.5 * v_last * v_last / b, 0.0
        else:
            x_floor = x_last + v_last * age_s - 0.5 * b * age_s * age_s
            v_floor = v_last - b * age_s
        sx, sv = math.sqrt(g.cov[0, 0]), math.sqrt(g.cov[1, 1])
        x_lo = max(x - self.z * sx, min(x_floor, x))
        if self.z > 0.0:
            sv = min(sv, max(v - v_floor, 0.0) / self.z)
        return x_lo, sv

    def beliefs(self, beliefs: dict[int, Belief], latest: dict, now_us: int) -> dict[int, Belief]:
        """The controller's beliefs from the predictor's ``beliefs`` (by sender), the newest
        packets ``latest`` (by sender) and the readings observed so far, at ``now_us``."""
        reanchor = self.predictor.reanchor
        pred_belief = None
        if self.track is not None:
            pkt = latest.get(self.pred)
            if pkt is not None:
                self._observe_packet(pkt)
            b = beliefs.get(self.pred)
            if self.track.started:
                g = self.track.estimate(now_us)
                x, v = float(g.mean[0]), max(float(g.mean[1]), 0.0)
                t_last, g_last = self.track.last()
                sd_last = g_last.std
                x_lo, sv = self._bounded(x, v, g, float(g_last.mean[0]) - self.z * sd_last[0],
                                         max(float(g_last.mean[1]) - self.z * sd_last[1], 0.0),
                                         (now_us - t_last) / 1e6)
                pred_belief = (self.predictor.sensed(self.pred, x_lo, v, sv) if b is None
                               else reanchor(b, x_lo, v, sv))
            else:
                pred_belief = b
        out: dict[int, Belief] = {}
        for j, b in beliefs.items():
            if j == self.pred and self.track is not None:
                continue
            pkt = latest.get(j)
            if pkt is None:
                out[j] = b
                continue
            if j != self.pred and now_us - pkt.t_gen_us > self.max_age_us:
                continue  # too old to believe: no ghost
            g = self.shared.estimate(pkt, now_us)
            x_lo, sv = self._bounded(float(b.x_m[0]), float(b.v_mps[0]), g, pkt.x_m,
                                     max(pkt.v_mps, 0.0), (now_us - pkt.t_gen_us) / 1e6)
            v_std0 = math.hypot(float(b.v_std_mps[0]), sv)
            out[j] = reanchor(b, x_lo, float(b.v_mps[0]), v_std0)
        if pred_belief is not None:
            out[self.pred] = pred_belief
        return out


def packet_forecast_factory(predictor):
    """``pkt -> PacketForecast`` cached per packet (the platoon's tracks share it)."""
    cache: dict[tuple[int, int], PacketForecast] = {}

    def forecast(pkt) -> PacketForecast:
        key = (pkt.sender, pkt.seq)
        fc = cache.get(key)
        if fc is None:
            if len(cache) > 512:
                cache.clear()
            fc = cache[key] = PacketForecast(pkt, predictor.gp_model)
        return fc

    return forecast


def margin_sigma(scenario) -> float:
    """``z`` of a scenario: ``estimation.margin_sigma``, or with -1 the standard normal
    quantile of ``1 - controller.smpc.chance_level_per_step`` (2.33 by default)."""
    z = scenario.estimation.margin_sigma
    if z != -1.0:
        return float(z)
    from statistics import NormalDist

    return NormalDist().inv_cdf(1.0 - scenario.controller.smpc.chance_level_per_step)


def make_fusions(scenario, predictor, belief_modes) -> list[Fusion | None]:
    """One :class:`Fusion` per follower whose controller builds predicted beliefs, with
    ``estimation.model = "kalman"`` (None for the leader, for ``hold``-mode controllers and
    with ``raw``); the packet-only estimates shared by the platoon."""
    est = scenario.estimation
    if est.model != "kalman":
        return [None] * len(belief_modes)
    pl = scenario.platoon
    from .tracks import packet_state_cov

    shared = PacketEstimates(est.jerk_psd_m2ps5,
                             packet_state_cov(est.packet_position_std_m,
                                              est.packet_speed_std_mps,
                                              est.packet_accel_std_mps2),
                             (min(pl.accel_min_mps2, pl.input_min_mps2),
                              max(pl.accel_max_mps2, pl.input_max_mps2)),
                             packet_forecast_factory(predictor),
                             jerk_psd_unknown=est.jerk_psd_unknown_m2ps5)
    sensor = scenario.sensor.model_params
    if hasattr(sensor, "gap_noise_std_m"):
        floor = 1e-3  # an exact reading still leaves the update well posed
        reading_cov = np.diag([max(sensor.gap_noise_std_m, floor) ** 2,
                               max(sensor.range_rate_noise_std_mps, floor) ** 2])
    else:
        reading_cov = None
    z = margin_sigma(scenario)
    return [Fusion(i, shared, predictor, reading_cov, z, est.max_packet_age_s, est.history_s)
            if i > 0 and mode == "predict" else None
            for i, mode in enumerate(belief_modes)]
