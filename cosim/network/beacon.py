"""The beacon (packet) a vehicle broadcasts, and a receiver's table of latest packets.

Model-based communication: besides its state, a beacon carries the sender's last speed samples
and the hyper-parameters of the Gaussian process fitted to them (so a receiver can forecast the
sender when later packets are lost), and the sender's MPC plan for the next N steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Beacon", "PacketTable"]


@dataclass(frozen=True, slots=True)
class Beacon:
    """One broadcast packet: a small immutable value.

    Parameters
    ----------
    sender : int
        Vehicle id of the sender.
    seq : int
        Sequence number (0, 1, 2, ... per sender; -1 for the initial steady-state packet).
    t_gen_us : int
        Generation time (integer microseconds).
    x_m, v_mps, a_mps2, u_mps2 : float
        Sender's position, speed, acceleration and applied input at generation time.
    speed_samples_mps : ndarray (read-only)
        The sender's most recent speed samples, oldest first, ``sample_period_s`` apart; they
        are the speeds measured at its control ticks, the last at ``plan_t_us`` (which is the
        generation time unless beacons are offset from the ticks). The GP's time origin is
        ``plan_t_us``.
    sample_period_s : float
        Spacing of the speed samples.
    gp_gamma_s, gp_noise_mps, gp_signal_mps : float
        The sender's GP hyper-parameters (NaN when the GP is disabled).
    gp_mean : str
        The GP's mean function ("centred", "zero" or "linear").
    plan_t_us : int
        Time of the control tick that computed the plan (its step k = 0).
    plan_x_m, plan_v_mps, plan_a_mps2 : ndarray (read-only), shape (N+1,)
        The sender's MPC plan: positions, speeds and accelerations at plan_t + k t_s,
        k = 0..N (k = 0 is the sender's state at that tick, k >= 1 its prediction).
    plan_step_s : float
        Step t_s of the plan (the sender's control period).
    gp : GPModel or None
        The sender's fitted model, a cache of what a receiver rebuilds from ``speed_samples_mps``
        and the ``gp_*`` fields (identical numbers; not part of the packet's content, equality
        or repr). ``None``: the receiver rebuilds it.
    """

    sender: int
    seq: int
    t_gen_us: int
    x_m: float
    v_mps: float
    a_mps2: float
    u_mps2: float
    speed_samples_mps: np.ndarray
    sample_period_s: float
    gp_gamma_s: float
    gp_noise_mps: float
    gp_signal_mps: float
    gp_mean: str
    plan_t_us: int
    plan_x_m: np.ndarray
    plan_v_mps: np.ndarray
    plan_a_mps2: np.ndarray
    plan_step_s: float
    gp: Any = field(default=None, compare=False, repr=False)

    @property
    def has_gp(self) -> bool:
        """True when the packet carries GP hyper-parameters (``gp_gamma_s`` finite)."""
        return math.isfinite(self.gp_gamma_s)


class PacketTable:
    """A receiver's newest packet per sender.

    The newest generation time wins: a packet older than the one held (an out-of-order
    arrival) is counted in :attr:`stale` and ignored.
    """

    __slots__ = ("latest", "stale", "received")

    def __init__(self) -> None:
        self.latest: dict[int, Beacon] = {}
        self.stale = 0
        self.received = 0

    def receive(self, beacon: Beacon) -> bool:
        """Store ``beacon`` unless a newer one from the same sender is held; True if stored."""
        held = self.latest.get(beacon.sender)
        self.received += 1
        if held is not None and held.t_gen_us >= beacon.t_gen_us:
            self.stale += 1
            return False
        self.latest[beacon.sender] = beacon
        return True

    def deliver_event(self, event) -> None:
        """SimPy callback: the event's value is the arriving beacon."""
        self.receive(event.value)
