"""The SimPy engine: it owns the clock and schedules the vehicles' parts and the links.

The clock is an integer number of microseconds. Events at the same instant run in this order
(SimPy orders its queue by time, then priority, then insertion; we give each kind of event its
own priority):

1. ``PLANT``: the plant advances one exact-integration step to the instant;
2. ``DELIVERY``: packets arriving at the instant enter the receivers' tables;
3. ``CONTROL``: every vehicle's control tick (sensor -> estimator -> controller -> sender);
4. ``BEACON``: beacons leave (right after the sender's tick, carrying the plan just computed)
   and are handed to each out-link, which decides loss and latency.

Consequences: a packet that arrives at or before a tick is visible to that tick; with zero
latency, a follower at tick k uses the plans its predecessors computed at tick k-1 (their
beacon left after the ticks of instant k-1 and arrived at that same instant, after the ticks).
Within one priority, vehicles run in id order.

With ``collision.action = "end"`` the plant freezes at the first collision; the engine then
schedules a stop event at that plant step's instant, ahead of everything else at that instant
(priority ``PLANT``), so the run ends there: the ticks, beacons and deliveries of that instant
and later never happen, and the recorded arrays hold the ticks simulated (those before it).

What a vehicle does is in its parts (:mod:`cosim.parts`): the engine builds them, starts one
process per role, and hands every tick and packet to the :class:`~cosim.parts.Recorder`.
"""

from __future__ import annotations

import time

import numpy as np
import simpy
from simpy.core import Environment, StopSimulation

from . import rng
from .config import ConfigError, Scenario
from .control import make_controller
from .control.base import Observation
from .leader import make_profile
from .network.channel import US_PER_S, Link, make_link
from .parts import Estimator, GPFits, Recorder, RunTrace, Sender, Vehicle
from .parts.sensor import make_sensor
from .predict import Predictor
from .topology import in_neighbors, load_topology
from .vehicle import Plant, PlantParams

__all__ = ["PLANT", "DELIVERY", "CONTROL", "BEACON", "PhasedTimeout", "Simulation", "RunTrace"]

PLANT, DELIVERY, CONTROL, BEACON = 0, 1, 2, 3
"""Same-instant priorities (lower runs first)."""


class PhasedTimeout(simpy.events.Event):
    """A timeout that fires after ``delay_us`` with a same-instant ``priority``."""

    def __init__(self, env: Environment, delay_us: int, priority: int, value=None):
        self.env = env
        self.callbacks = []
        self._value = value
        self._ok = True
        self._delay = delay_us
        env.schedule(self, priority, delay_us)


def _us(seconds: float) -> int:
    return int(round(seconds * US_PER_S))


def _events_scheduled(env: Environment) -> int:
    """Events scheduled so far (SimPy numbers them with a counter); -1 if unavailable."""
    counter = getattr(env, "_eid", None)
    return next(counter) if counter is not None else -1


class Simulation:
    """One run of a scenario. Build, then :meth:`run` once.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario (its timing is consistent: :class:`~cosim.config.TimingConfig`
        checks that the plant step divides the control period and the beacon offset).
    miqp_dump : object, optional
        A sink with ``offer(vehicle, tick, controller)`` called after each follower tick, used
        by ``cosim run --dump-miqp``.

    Attributes
    ----------
    vehicles : list of Vehicle
        The vehicles' parts, by id.
    links : list of Link
        Every directed link of the topology, sorted by (sender, receiver).
    """

    def __init__(self, scenario: Scenario, miqp_dump=None):
        self.sc = sc = scenario
        pl, tm = sc.platoon, sc.timing
        self.n = n = pl.n_vehicles
        self.step_us = _us(tm.control_period_s)
        self.beacon_us = _us(tm.beacon_period_s)
        self.offset_us = _us(tm.beacon_offset_s)
        self.plant_us = _us(tm.plant_step_s)
        self.duration_us = _us(sc.duration_s)
        self.n_ticks = -(-self.duration_us // self.step_us)
        self.horizon = sc.controller.horizon_steps
        self.ts = tm.control_period_s
        self.profile = make_profile(sc.leader, pl.speed_max_mps)
        self.graph = load_topology(sc.topology, n)
        in_nb = [in_neighbors(self.graph, i) for i in range(n)]
        self.miqp_dump = miqp_dump

        v0 = self.profile.initial_speed_mps
        gap0 = pl.headway_s * v0 + pl.standstill_m
        x0 = -np.arange(n) * (gap0 + pl.length_m)
        self.plant = Plant(x0, np.full(n, v0), np.zeros(n),
                           PlantParams(driveline_bandwidth_per_s=pl.driveline_bandwidth_per_s,
                                       length_m=pl.length_m), tm.plant_step_s,
                           collision_action=sc.collision.action)
        if self.plant.ended_at_s is not None:
            raise ConfigError('collision.action = "end": the initial gaps are already 0 (a '
                              "standing start with platoon.standstill_m = 0), so the run would "
                              "end before its first tick", "collision.action")
        self._end_us: int | None = None
        self._streams: list[tuple[np.random.Generator, dict]] = []

        # links, with their keyed streams
        self.links: list[Link] = []
        self.out_links: list[list[Link]] = [[] for _ in range(n)]
        for s, r in sorted(self.graph.edges):
            link = make_link(sc.channel, s, r, self.graph.edges[s, r],
                             self._stream("loss", s, r), self._stream("latency", s, r),
                             distance_m=float(abs(x0[s] - x0[r])))
            self.links.append(link)
            self.out_links[s].append(link)
        link_index = {(lk.sender, lk.receiver): i for i, lk in enumerate(self.links)}
        # per receiver: (in-neighbour, link index), in in-neighbour order
        self._in_links = [[(j, link_index[(j, i)]) for j in in_nb[i]] for i in range(n)]

        fresh = sc.prediction.fresh_age_s
        if fresh == -1.0:
            # the newest packet one can expect is at most one beacon period (plus jitter) old
            # when it arrives; allow the largest link's 95th-percentile latency on top
            worst = max((lk.latency.p95_s for lk in self.links), default=0.0)
            fresh = tm.beacon_period_s + tm.beacon_jitter_s + worst
        predictor = Predictor(self.horizon, self.ts, fresh,
                              clip_speed_at_zero=sc.prediction.clip_speed_at_zero)

        # the vehicles' parts; with the range sensor, a follower always knows its immediate
        # predecessor (heard or not), so the predecessor is one of its controller's inputs
        known = [tuple(sorted(set(in_nb[i]) | {i - 1})) if sc.sensor.enabled and i > 0
                 else in_nb[i] for i in range(n)]
        self.gp_fits = GPFits(sc.gp, self.ts)
        controllers = [make_controller(sc, i, known[i], self.profile) for i in range(n)]
        # a sender's GP is fitted only when it can be used: a receiver of its beacons builds
        # predicted beliefs, or the predictions (every receiver's GP forecasts) are recorded
        fits_gp = [sc.output.predictions
                   or any(controllers[lk.receiver].belief_mode == "predict"
                          for lk in self.out_links[i]) for i in range(n)]
        self.vehicles = [
            Vehicle(vehicle=i, sensor=make_sensor(sc, self.plant, i,
                                                  self._stream("sensor", i)),
                    estimator=Estimator(i, known[i], predictor, controllers[i].belief_mode,
                                        length_m=pl.length_m,
                                        speed_noise_std_mps=sc.sensor.range_rate_noise_std_mps),
                    controller=controllers[i],
                    sender=Sender(i, self.horizon, self.ts, v0, self.gp_fits,
                                  fits_gp=fits_gp[i]))
            for i in range(n)]
        self.recorder = Recorder(self.n_ticks, n, [(lk.sender, lk.receiver) for lk in self.links],
                                 predictions=sc.output.predictions)
        self._initial_packets(v0)

    def _initial_packets(self, v0: float) -> None:
        """Every receiver holds a steady-state packet from one beacon period before t = 0."""
        t_gen = -self.beacon_us
        for veh in self.vehicles:
            s = veh.vehicle
            x = float(self.plant.x_m[s]) - v0 * self.beacon_us / US_PER_S
            pkt = veh.sender.initial_beacon(t_gen, x, v0)
            for link in self.out_links[s]:
                self.vehicles[link.receiver].estimator.table.latest[s] = pkt

    # -- processes -------------------------------------------------------------------------

    def _plant_proc(self, env):
        plant = self.plant
        while True:
            yield PhasedTimeout(env, self.plant_us, PLANT)
            plant.step()
            if plant.ended_at_s is not None:  # collision.action = "end"
                self._end_us = env.now
                stop = PhasedTimeout(env, 0, PLANT)
                stop.callbacks.append(StopSimulation.callback)
                return

    def _control_proc(self, env, veh: Vehicle):
        yield PhasedTimeout(env, 0, CONTROL)
        for k in range(self.n_ticks):
            if k:
                yield PhasedTimeout(env, self.step_us, CONTROL)
            self._tick(env.now, k, veh)

    def _beacon_proc(self, env, veh: Vehicle):
        i = veh.vehicle
        if not self.out_links[i] and not self.sc.output.predictions:
            return
        tm = self.sc.timing
        jitter = self._stream("jitter", i)
        phase_us = self.offset_us
        if tm.beacon_phase == "random":
            phase_us += self._quantise(jitter.random() * self.beacon_us) % self.beacon_us
        jitter_us = _us(tm.beacon_jitter_s)
        k = 0
        while True:
            t = phase_us + k * self.beacon_us
            if jitter_us:
                t += self._quantise(jitter.random() * jitter_us)
            if t >= self.duration_us:
                return
            self.gp_fits.schedule(t, veh.sender)
            yield PhasedTimeout(env, t - env.now, BEACON)
            self._beacon(env, veh)
            k += 1

    def _quantise(self, t_us: float) -> int:
        """Round a time offset down to the plant step (beacons see the plant's state)."""
        return int(t_us) // self.plant_us * self.plant_us

    # -- the work at each event ------------------------------------------------------------

    def _tick(self, now_us: int, k: int, veh: Vehicle) -> None:
        i = veh.vehicle
        m = veh.sensor.measure(now_us)
        beliefs = veh.estimator.beliefs(now_us, m)
        rec = self.recorder
        rec.beliefs(k, self._in_links[i], beliefs)
        sender = veh.sender
        obs = Observation(now_us / US_PER_S, i, m.x_m, m.v_mps, m.a_mps2, sender.u_mps2,
                          beliefs)
        cmd = veh.controller.tick(obs)
        self.plant.u_mps2[i] = float(cmd.u_mps2)
        sender.after_tick(now_us, m.x_m, m.v_mps, m.a_mps2, cmd)
        if rec.prediction_rows is not None:
            rec.forecasts(k, i, veh.estimator.forecasts(now_us, self.horizon, self.ts))
        rec.control(k, i, m, cmd)
        if self.miqp_dump is not None and i > 0:
            self.miqp_dump.offer(i, k, veh.controller)

    def _beacon(self, env, veh: Vehicle) -> None:
        now = env.now
        i = veh.vehicle
        x, v, a = self.plant.state[i].tolist()
        pkt = veh.sender.beacon(now, x, v, a)
        rec = self.recorder
        for link in self.out_links[i]:
            lat = link.transmit()
            rec.packet(now, i, link.receiver, pkt.seq, lat)
            if lat is not None:
                ev = PhasedTimeout(env, lat, DELIVERY, pkt)
                ev.callbacks.append(self.vehicles[link.receiver].estimator.table.deliver_event)

    def _stream(self, kind: str, sender: int = 0, receiver: int = 0) -> np.random.Generator:
        """A keyed stream of this run (:func:`cosim.rng.stream`), kept with its initial state."""
        g = rng.stream(self.sc.seed, self.sc.trial, kind, sender, receiver)
        self._streams.append((g, g.bit_generator.state))
        return g

    def seed_independent(self) -> bool:
        """True when no keyed stream of the run has drawn a number (so far): the seed and the
        trial enter a run only through its streams, so such a run's outputs are those of any
        other seed and trial (the study runner replicates it instead of rerunning it)."""
        return all(g.bit_generator.state == s0 for g, s0 in self._streams)

    # -- run -------------------------------------------------------------------------------

    def run(self) -> RunTrace:
        """Run the scenario to its end (or, with ``collision.action = "end"``, to its first
        collision) and return the raw trace."""
        env = Environment(initial_time=0)
        t0 = time.perf_counter()
        env.process(self._plant_proc(env))
        for veh in self.vehicles:
            env.process(self._control_proc(env, veh))
        for veh in self.vehicles:
            env.process(self._beacon_proc(env, veh))
        env.run(until=self.duration_us)
        wall = time.perf_counter() - t0
        if self._end_us is None:
            n_ticks, ended_at_s, cause = self.n_ticks, self.sc.duration_s, "duration"
        else:  # the ticks before the stop instant were simulated
            n_ticks = -(-self._end_us // self.step_us)
            ended_at_s, cause = float(self.plant.ended_at_s), "collision"
        return self.recorder.trace(
            t_s=np.arange(n_ticks) * self.step_us / US_PER_S, plant=self.plant,
            stale=np.array([veh.estimator.table.stale for veh in self.vehicles]),
            gp_fits=self.gp_fits.fits, gp_failures=self.gp_fits.failures, wall_time_s=wall,
            events=_events_scheduled(env), ended_at_s=ended_at_s, end_cause=cause,
            seed_independent=self.seed_independent())
