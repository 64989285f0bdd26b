"""What a run records: per tick and vehicle, per link, per packet (the raw trace).

The :class:`Recorder` preallocates its per-tick arrays: one record of dtype :data:`TICK_DTYPE`
per tick and vehicle (written in one assignment per control tick), one array per quantity per
tick and link; it collects packets and forecasts as they happen. :meth:`Recorder.trace`
returns the :class:`RunTrace` (one array per quantity) that :mod:`cosim.results` turns into
tables.

Packets are a numpy structured array of dtype :data:`PACKET_DTYPE`, one row per packet per
link in sending order: ``t_send_us`` (generation time, integer microseconds), ``sender``,
``receiver``, ``seq`` (the sender's sequence number) and ``latency_us`` (integer microseconds;
``-1`` for a lost packet).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..control.base import SOURCE_CODES, Belief, Command
from .sensor import Measurement

__all__ = ["PACKET_DTYPE", "TICK_DTYPE", "RunTrace", "Recorder"]

PACKET_DTYPE = np.dtype([("t_send_us", np.int64), ("sender", np.int64), ("receiver", np.int64),
                         ("seq", np.int64), ("latency_us", np.int64)])
"""One packet on one link; ``latency_us = -1``: lost."""

LOST = -1
"""``latency_us`` of a lost packet."""

TICK_DTYPE = np.dtype([
    ("x_m", np.float64), ("v_mps", np.float64), ("a_mps2", np.float64),
    ("sensed_gap_m", np.float64), ("sensed_range_rate_mps", np.float64),
    ("u_mps2", np.float64), ("eb", np.bool_), ("solved", np.bool_), ("nodes", np.float64),
    ("qp_solves", np.float64), ("node_limit", np.bool_), ("events_active", np.bool_),
    ("solve_time_s", np.float64), ("eb_safe_stop", np.bool_)])
"""What a vehicle's control tick records (:meth:`Recorder.control`): its measurement, its
command and the command's diagnostics; the fields are the :class:`RunTrace` arrays of the same
names."""


@dataclass
class RunTrace:
    """Raw arrays recorded by a run; :mod:`cosim.results` turns them into tables.

    ``K`` ticks, ``n`` vehicles, ``L`` links (in :attr:`links` order). Per tick and vehicle:
    the true state at the tick (``x_m, v_mps, a_mps2``), the input applied (``u_mps2``), the
    controller's EB status (``eb``), whether the tick was solved (``solved``; the fallback
    input was applied otherwise), branch-and-bound nodes and QP solves (``nodes``,
    ``qp_solves``), node-limit hits and whether the uncertain events were active. Per tick and
    link: the belief source code (:data:`cosim.control.base.SOURCE_CODES`, 0 = no belief) and
    the age of the newest packet held (``aoi_s``, NaN = none). ``packets``: see
    :data:`PACKET_DTYPE`.

    Per vehicle, from the plant (``docs/model.md``, Collisions): the minimum gap, collisions as
    the rear vehicle, time in collision, the first collision's instant and the largest impact
    speed (NaN without a collision), and the instant it came to rest in a collision
    (``collision.action = "stop"``; NaN otherwise). ``ended_at_s`` is when the run ended:
    ``end_cause = "collision"`` (``collision.action = "end"``: the first collision; ``K`` is
    then the number of ticks before it) or ``"duration"`` (the scenario's duration).
    """

    t_s: np.ndarray            # (K,)
    x_m: np.ndarray            # (K, n)
    v_mps: np.ndarray
    a_mps2: np.ndarray
    u_mps2: np.ndarray
    eb: np.ndarray             # (K, n) bool
    solved: np.ndarray         # (K, n) bool
    nodes: np.ndarray          # (K, n)
    qp_solves: np.ndarray      # (K, n)
    node_limit: np.ndarray     # (K, n) bool
    events_active: np.ndarray  # (K, n) bool
    solve_time_s: np.ndarray   # (K, n) (wall time: never written to CSV)
    links: list[tuple[int, int]]
    source: np.ndarray         # (K, L) int8: belief source code per link and tick
    aoi_s: np.ndarray          # (K, L): age of the newest packet at each tick
    packets: np.ndarray        # (P,) PACKET_DTYPE
    stale: np.ndarray          # (n,) out-of-order arrivals ignored per receiver
    min_gap_m: np.ndarray      # (n,) true minimum gap at plant-step resolution
    collisions: np.ndarray     # (n,) collision onsets (true gap <= 0)
    collision_time_s: np.ndarray
    first_collision_s: np.ndarray  # (n,) NaN: none
    impact_speed_mps: np.ndarray   # (n,) NaN: none
    rest_since_s: np.ndarray       # (n,) NaN: never at rest after a collision
    ended_at_s: float
    end_cause: str                 # "duration" | "collision"
    gp_fits: int
    gp_failures: int
    wall_time_s: float
    events: int
    predictions: list | None = None
    sensed_gap_m: np.ndarray | None = None           # (K, n) range-sensor gap, NaN = none
    sensed_range_rate_mps: np.ndarray | None = None  # (K, n)
    eb_safe_stop: np.ndarray | None = None  # (K, n) bool: EB entered by the safe-stop check
    seed_independent: bool = False  # no keyed stream drew (see Simulation.seed_independent)


def packet_array(rows: list[tuple[int, int, int, int, int]]) -> np.ndarray:
    """Packets as a structured array (rows ``(t_send_us, sender, receiver, seq, latency_us)``)."""
    return np.array(rows, dtype=PACKET_DTYPE) if rows else np.zeros(0, PACKET_DTYPE)


class Recorder:
    """Records one run.

    Parameters
    ----------
    n_ticks, n_vehicles : int
        Ticks (K) and vehicles (n).
    links : list of (sender, receiver)
        The links, in the order of the per-link arrays.
    predictions : bool
        Also record the forecasts of every in-neighbour at every tick.
    """

    def __init__(self, n_ticks: int, n_vehicles: int, links: list[tuple[int, int]],
                 predictions: bool = False):
        k, n = n_ticks, n_vehicles
        self.links = list(links)
        self.link_index = {lk: i for i, lk in enumerate(self.links)}
        self.ticks = np.zeros((k, n), dtype=TICK_DTYPE)
        self.ticks["solved"] = True
        self.ticks["sensed_gap_m"] = np.nan
        self.ticks["sensed_range_rate_mps"] = np.nan
        self.source = np.zeros((k, len(self.links)), dtype=np.int8)
        self.aoi_s = np.full((k, len(self.links)), np.nan)
        self.packet_rows: list[tuple[int, int, int, int, int]] = []
        self.prediction_rows: list | None = [] if predictions else None

    def beliefs(self, k: int, links: list[tuple[int, int]], beliefs: dict[int, Belief]) -> None:
        """The sources and packet ages of a receiver's beliefs at tick ``k``; ``links`` =
        (sender, link index) of its in-neighbours."""
        src, aoi = self.source[k], self.aoi_s[k]
        for j, li in links:
            b = beliefs.get(j)
            if b is not None:
                src[li] = SOURCE_CODES[b.source]
                aoi[li] = b.age_s

    def control(self, k: int, i: int, m: Measurement, cmd: Command) -> None:
        """Vehicle ``i``'s measurement and command at tick ``k``."""
        get = cmd.info.get
        self.ticks[k, i] = (
            m.x_m, m.v_mps, m.a_mps2, m.gap_m, m.range_rate_mps, cmd.u_mps2, cmd.eb,
            cmd.solved, get("nodes", 0.0), get("qp_solves", 0.0), get("node_limit", 0.0),
            get("events_active", 0.0), get("solve_time_s", 0.0), get("eb_safe_stop", 0.0))

    def packet(self, t_send_us: int, sender: int, receiver: int, seq: int,
               latency_us: int | None) -> None:
        """One packet on one link (``latency_us`` None: lost)."""
        self.packet_rows.append((t_send_us, sender, receiver, seq,
                                 LOST if latency_us is None else latency_us))

    def forecasts(self, k: int, i: int, rows) -> None:
        """Receiver ``i``'s forecasts at tick ``k``: ``(sender, age_s, plan, mean, std)``."""
        for j, age_s, plan, mean, std in rows:
            src = int(self.source[k, self.link_index[(j, i)]])
            self.prediction_rows.append((k, i, j, age_s, src, plan, mean, std))

    def trace(self, t_s: np.ndarray, plant, stale: np.ndarray, gp_fits: int, gp_failures: int,
              wall_time_s: float, events: int, ended_at_s: float,
              end_cause: str = "duration", seed_independent: bool = False) -> RunTrace:
        """The finished trace (with the plant's collision and gap tracking), truncated to the
        ``len(t_s)`` ticks simulated (fewer than preallocated when the run ended early)."""
        k = len(t_s)
        if k > len(self.ticks):
            raise ValueError(f"{k} ticks simulated, {len(self.ticks)} recorded")
        ticks = self.ticks[:k]
        per_tick = {name: np.ascontiguousarray(ticks[name]) for name in TICK_DTYPE.names}
        cut = (lambda a: a[:k]) if k < len(self.ticks) else (lambda a: a)  # noqa: E731
        return RunTrace(
            t_s=t_s, **per_tick, links=list(self.links), source=cut(self.source),
            aoi_s=cut(self.aoi_s), packets=packet_array(self.packet_rows), stale=stale,
            min_gap_m=plant.min_gap_m.copy(), collisions=plant.collisions.copy(),
            collision_time_s=plant.collision_time_s.copy(),
            first_collision_s=plant.first_collision_s.copy(),
            impact_speed_mps=plant.impact_speed_mps.copy(),
            rest_since_s=plant.rest_since_s.copy(), ended_at_s=float(ended_at_s),
            end_cause=end_cause, gp_fits=gp_fits, gp_failures=gp_failures,
            wall_time_s=wall_time_s, events=events, predictions=self.prediction_rows,
            seed_independent=bool(seed_independent))
