"""Assembly: what one run of a scenario is made of, built before the clock starts.

:func:`assemble` builds a :class:`Platoon`: the plant at its initial state, one link per
directed edge of the topology, each vehicle's parts (:mod:`cosim.parts`), the GP fits and the
recorder; the engine (:mod:`cosim.engine`) then only schedules them. The rules that tie the
parts together live in the part they govern; the assembly only asks:

* the freshness window of the beliefs: :func:`cosim.predict.fresh_age_s` (its default allows
  the largest link's 95th-percentile latency);
* a controller's inputs: the vehicles its vehicle hears plus those its sensor measures
  (:meth:`cosim.parts.sensor.Sensor.known`);
* whether a sender fits its GP: :meth:`cosim.parts.GPFits.wanted` (only when a receiver of its
  beacons can use it);
* the packets held at t = 0: every receiver holds its in-neighbours' steady-state packets of
  one beacon period before t = 0 (:meth:`cosim.parts.Sender.initial_beacon`,
  :meth:`cosim.parts.Estimator.accept_initial`).

Every random number of a run comes from a keyed stream (:func:`cosim.rng.stream`) made here
and kept in :class:`KeyedStreams`, which also tells whether any of them drew.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from . import rng
from .config import ConfigError, Scenario
from .control import make_controller
from .estimation.fusion import make_fusions
from .leader import SpeedProfile, make_profile
from .network.channel import US_PER_S, Link, make_link
from .parts import Estimator, GPFits, Recorder, Sender, Vehicle, make_sensor
from .predict import Predictor, fresh_age_s
from .topology import in_neighbors, load_topology
from .vehicle import Plant, PlantParams

if TYPE_CHECKING:  # networkx is imported on first use (cosim.topology builds the graph)
    import networkx as nx

__all__ = ["Clocks", "KeyedStreams", "Platoon", "assemble", "to_us"]


def to_us(seconds: float) -> int:
    """``seconds`` as integer microseconds (the engine's clock), rounded."""
    return int(round(seconds * US_PER_S))


@dataclass(frozen=True, kw_only=True, slots=True)
class Clocks:
    """A run's periods and duration on the engine's integer-microsecond clock.

    Parameters
    ----------
    control_us, beacon_us, beacon_offset_us, beacon_jitter_us, plant_us, duration_us : int
        ``timing.control_period_s``, ``timing.beacon_period_s``, ``timing.beacon_offset_s``,
        ``timing.beacon_jitter_s``, ``timing.plant_step_s`` and ``duration_s``.
    n_ticks : int
        Control ticks of a run to its end (the last one before ``duration_us``).
    """

    control_us: int
    beacon_us: int
    beacon_offset_us: int
    beacon_jitter_us: int
    plant_us: int
    duration_us: int
    n_ticks: int

    @classmethod
    def of(cls, scenario: Scenario) -> Clocks:
        """The clocks of ``scenario``."""
        tm = scenario.timing
        control_us, duration_us = to_us(tm.control_period_s), to_us(scenario.duration_s)
        return cls(control_us=control_us, beacon_us=to_us(tm.beacon_period_s),
                   beacon_offset_us=to_us(tm.beacon_offset_s),
                   beacon_jitter_us=to_us(tm.beacon_jitter_s), plant_us=to_us(tm.plant_step_s),
                   duration_us=duration_us, n_ticks=-(-duration_us // control_us))


class KeyedStreams:
    """The keyed random streams of one run (:func:`cosim.rng.stream`), each kept with its
    initial state.

    Parameters
    ----------
    seed, trial : int
        The scenario's root seed and trial.
    """

    def __init__(self, seed: int, trial: int):
        self.seed, self.trial = int(seed), int(trial)
        self._made: list[tuple[np.random.Generator, dict]] = []

    def stream(self, kind: str, sender: int = 0, receiver: int = 0) -> np.random.Generator:
        """A new generator of the stream ``(kind, sender, receiver)`` of this run."""
        g = rng.stream(self.seed, self.trial, kind, sender, receiver)
        self._made.append((g, g.bit_generator.state))
        return g

    def untouched(self) -> bool:
        """True when no stream made so far has drawn a number."""
        return all(g.bit_generator.state == s0 for g, s0 in self._made)


@dataclass(frozen=True, kw_only=True, slots=True)
class Platoon:
    """Everything one run is made of (built by :func:`assemble`).

    Parameters
    ----------
    clocks : Clocks
        Periods and duration in integer microseconds.
    profile : SpeedProfile
        The leader's reference.
    graph : networkx.DiGraph
        The information-flow topology (who hears whom).
    plant : Plant
        The truth, at the initial state.
    links : tuple of Link
        Every directed link of the topology, sorted by (sender, receiver).
    out_links : tuple of tuple of Link
        Per vehicle, the links its beacons leave on.
    in_links : tuple of tuple of (int, int)
        Per receiver, ``(in-neighbour, index in links)`` in in-neighbour order.
    vehicles : tuple of Vehicle
        The vehicles' parts, by id.
    beacons : tuple of bool
        Per vehicle, whether it beacons: someone hears it, or the predictions are recorded.
    jitter : tuple of numpy.random.Generator
        Per vehicle, its keyed ``jitter`` stream (random beacon phase and jitter).
    gp_fits : GPFits
        The platoon's GP fits.
    recorder : Recorder
        Records the run.
    streams : KeyedStreams
        Every keyed stream of the run.
    """

    clocks: Clocks
    profile: SpeedProfile
    graph: nx.DiGraph
    plant: Plant
    links: tuple[Link, ...]
    out_links: tuple[tuple[Link, ...], ...]
    in_links: tuple[tuple[tuple[int, int], ...], ...]
    vehicles: tuple[Vehicle, ...]
    beacons: tuple[bool, ...]
    jitter: tuple[np.random.Generator, ...]
    gp_fits: GPFits
    recorder: Recorder
    streams: KeyedStreams


def assemble(scenario: Scenario) -> Platoon:
    """Build the platoon of ``scenario`` (see the module docstring).

    Raises
    ------
    ConfigError
        What only building can find: a leader profile above the speed limit, a topology or
        link setting that does not fit, ``collision.action = "end"`` with a collision at t = 0.
    """
    sc = scenario
    pl, tm = sc.platoon, sc.timing
    n = pl.n_vehicles
    clocks = Clocks.of(sc)
    streams = KeyedStreams(sc.seed, sc.trial)
    profile = make_profile(sc.leader, pl.speed_max_mps)
    graph = load_topology(sc.topology, n)
    heard = [in_neighbors(graph, i) for i in range(n)]

    # the platoon cruises at the reference's initial speed, at the equilibrium gaps
    v0 = profile.initial_speed_mps
    gap0 = pl.headway_s * v0 + pl.standstill_m
    x0 = -np.arange(n) * (gap0 + pl.length_m)
    plant = Plant(x0, np.full(n, v0), np.zeros(n),
                  PlantParams(driveline_bandwidth_per_s=pl.driveline_bandwidth_per_s,
                              length_m=pl.length_m), tm.plant_step_s,
                  collision_action=sc.collision.action)
    if plant.ended_at_s is not None:
        raise ConfigError('collision.action = "end": the initial gaps are already 0 (a '
                          "standing start with platoon.standstill_m = 0), so the run would "
                          "end before its first tick", "collision.action")

    links = tuple(make_link(sc.channel, s, r, graph.edges[s, r], streams.stream("loss", s, r),
                            streams.stream("latency", s, r),
                            distance_m=float(abs(x0[s] - x0[r])))
                  for s, r in sorted(graph.edges))
    by_sender: list[list[Link]] = [[] for _ in range(n)]
    for lk in links:
        by_sender[lk.sender].append(lk)
    out_links = tuple(map(tuple, by_sender))
    link_index = {(lk.sender, lk.receiver): k for k, lk in enumerate(links)}
    in_links = tuple(tuple((j, link_index[(j, i)]) for j in heard[i]) for i in range(n))

    predictor = Predictor(sc.controller.horizon_steps, tm.control_period_s,
                          fresh_age_s(sc, [lk.latency.p95_s for lk in links]),
                          clip_speed_at_zero=sc.prediction.clip_speed_at_zero)
    sensors = [make_sensor(sc, plant, i, streams.stream("sensor", i)) for i in range(n)]
    known = [sensors[i].known(heard[i]) for i in range(n)]
    controllers = [make_controller(sc, i, known[i], profile) for i in range(n)]
    gp_fits = GPFits(sc.gp, tm.control_period_s)
    predictions = sc.output.predictions
    fusions = make_fusions(sc, predictor, [c.belief_mode for c in controllers])
    vehicles = tuple(
        Vehicle(vehicle=i, sensor=sensors[i],
                estimator=Estimator(i, known[i], predictor, controllers[i].belief_mode,
                                    length_m=pl.length_m,
                                    speed_noise_std_mps=getattr(sc.sensor.model_params,
                                                                "range_rate_noise_std_mps",
                                                                0.0),
                                    fusion=fusions[i]),
                controller=controllers[i],
                sender=Sender(i, sc.controller.horizon_steps, tm.control_period_s, v0, gp_fits,
                              fits_gp=gp_fits.wanted(
                                  [controllers[lk.receiver].belief_mode for lk in out_links[i]],
                                  predictions)))
        for i in range(n))
    recorder = Recorder(clocks.n_ticks, n, [(lk.sender, lk.receiver) for lk in links],
                        predictions=predictions)

    # every receiver holds a steady-state packet from one beacon period before t = 0
    for veh in vehicles:
        s = veh.vehicle
        x = float(plant.x_m[s]) - v0 * clocks.beacon_us / US_PER_S
        pkt = veh.sender.initial_beacon(-clocks.beacon_us, x, v0)
        for link in out_links[s]:
            vehicles[link.receiver].estimator.accept_initial(pkt)

    return Platoon(clocks=clocks, profile=profile, graph=graph, plant=plant, links=links,
                   out_links=out_links, in_links=in_links, vehicles=vehicles,
                   beacons=tuple(bool(out_links[i]) or predictions for i in range(n)),
                   jitter=tuple(streams.stream("jitter", i) for i in range(n)),
                   gp_fits=gp_fits, recorder=recorder, streams=streams)
