"""What a vehicle believes about the vehicles it hears: its packet table plus the predictor.

An :class:`Estimator` holds the vehicle's :class:`~cosim.network.beacon.PacketTable` (the newest
packet per sender: the initial packets, :meth:`Estimator.accept_initial`, then the links'
deliveries) and, at each control tick, turns the newest
packet of every in-neighbour into a :class:`~cosim.control.base.Belief` with the platoon's
shared :class:`~cosim.predict.Predictor` (which caches what several receivers of one packet
share). The belief mode (``predict`` or ``hold``) is the one the vehicle's controller declares
(:attr:`cosim.control.base.Controller.belief_mode`).

With a range-sensor reading of the immediate predecessor (:class:`~cosim.parts.sensor.
Measurement` with ``has_range``), that predecessor's belief is re-anchored at the measured
position and speed (:meth:`~cosim.predict.Predictor.reanchor`); without any packet from it, the
belief is the measurement held (:meth:`~cosim.predict.Predictor.sensed`). That is the ``raw``
estimation (``estimation.model = "raw"``): the reading taken as the truth.

With a :class:`~cosim.estimation.fusion.Fusion` (``estimation.model = "kalman"``, the default,
for controllers in ``predict`` mode), the readings and packets are fused by a Kalman filter
instead, and every belief carries the estimate's uncertainty (see :mod:`cosim.estimation`).
"""

from __future__ import annotations

import numpy as np

from ..control.base import Belief, BeliefMode
from ..estimation.fusion import Fusion
from ..network.beacon import Beacon, PacketTable
from ..network.channel import US_PER_S
from ..predict import Predictor
from .sensor import Measurement

__all__ = ["Estimator"]


class Estimator:
    """One vehicle's beliefs about its in-neighbours.

    Parameters
    ----------
    vehicle : int
        The receiver's id.
    in_neighbors : tuple of int
        The senders it hears, in the order beliefs are built.
    predictor : Predictor
        The platoon's shared predictor.
    mode : {"predict", "hold"}
        The belief mode its controller declares.
    length_m : float
        Vehicle length (the measured gap is bumper to bumper).
    speed_noise_std_mps : float
        Standard deviation of the sensor's range rate (the re-anchored speed's uncertainty;
        raw estimation only).
    fusion : Fusion, optional
        The follower's fusing estimator; None: the raw estimation.
    """

    __slots__ = ("vehicle", "in_neighbors", "predictor", "mode", "table", "length_m",
                 "speed_noise_std_mps", "fusion")

    def __init__(self, vehicle: int, in_neighbors: tuple[int, ...], predictor: Predictor,
                 mode: BeliefMode, *, length_m: float = 5.0, speed_noise_std_mps: float = 0.0,
                 fusion: Fusion | None = None):
        self.vehicle = int(vehicle)
        self.in_neighbors = tuple(in_neighbors)
        self.predictor = predictor
        self.mode = mode
        self.table = PacketTable()
        self.length_m = float(length_m)
        self.speed_noise_std_mps = float(speed_noise_std_mps)
        self.fusion = fusion

    def accept_initial(self, pkt: Beacon) -> None:
        """Hold ``pkt`` as its sender's newest packet before the run starts (the steady-state
        packet of one beacon period before t = 0); not counted as a delivery."""
        self.table.latest[pkt.sender] = pkt

    def beliefs(self, now_us: int, m: Measurement | None = None) -> dict[int, Belief]:
        """One belief per in-neighbour with a packet (in in-neighbour order) at ``now_us``;
        the immediate predecessor's re-anchored at the range reading of ``m`` if any."""
        latest = self.table.latest
        predictor = self.predictor
        belief = predictor.belief
        mode = self.mode
        out = {}
        for j in self.in_neighbors:
            pkt = latest.get(j)
            if pkt is not None:
                out[j] = belief(pkt, now_us, mode)
        fusion = self.fusion
        if fusion is not None:
            if m is not None and m.has_range:
                fusion.observe_reading(m.reading_t_us, m.ahead_x_m, m.ahead_v_mps)
            return fusion.beliefs(out, latest, now_us)
        if m is not None and m.has_range:
            j = self.vehicle - 1
            x_now = m.x_m + self.length_m + m.gap_m
            v_now = m.v_mps + m.range_rate_mps
            b = out.get(j)
            out[j] = (predictor.sensed(j, x_now, v_now, self.speed_noise_std_mps) if b is None
                      else predictor.reanchor(b, x_now, v_now, self.speed_noise_std_mps))
        return out

    def forecasts(self, now_us: int, horizon_steps: int, step_s: float):
        """Both forecasts of every in-neighbour's speed at steps 1..N (the paper's Fig. 3).

        Yields ``(sender, age_s, plan_mps, gp_mean_mps, gp_std_mps)`` per in-neighbour with a
        packet: the shared plan shifted by the packet's age (NaN beyond the plan) and the
        packet's GP mean and std (NaN without a GP), each of shape (N,).
        """
        steps = np.arange(1, horizon_steps + 1) * step_s
        predictor = self.predictor
        for j in self.in_neighbors:
            pkt = self.table.latest.get(j)
            if pkt is None:
                continue
            plan = predictor.plan_speeds(pkt, now_us)[1:]
            if pkt.has_gp:
                mean, std = predictor.gp_forecast(
                    pkt, (now_us - pkt.plan_t_us) / US_PER_S + steps)
            else:
                mean = std = np.full(horizon_steps, np.nan)
            yield j, (now_us - pkt.t_gen_us) / US_PER_S, plan, mean, std
