"""The SimPy engine: it owns the clock and schedules the vehicles' parts and the links.

The clock is an integer number of microseconds. Events at the same instant run in this order
(SimPy orders its queue by time, then priority, then insertion; we give each kind of event its
own priority):

1. ``PLANT``: the plant advances one exact-integration step to the instant;
2. ``DELIVERY``: packets arriving at the instant enter the receivers' tables;
3. ``CONTROL``: every vehicle's control tick (sensor -> estimator -> controller -> sender);
4. ``BEACON``: beacons leave (right after the sender's tick, carrying the plan just computed)
   and are handed to each out-link, which decides loss and latency;
5. ``PROGRESS``: the progress report, if any.

Consequences: a packet that arrives at or before a tick is visible to that tick; with zero
latency, a follower at tick k uses the plans its predecessors computed at tick k-1 (their
beacon left after the ticks of instant k-1 and arrived at that same instant, after the ticks).
Within one priority, vehicles run in id order.

With ``collision.action = "end"`` the plant freezes at the first collision; the engine then
schedules a stop event at that plant step's instant, ahead of everything else at that instant
(priority ``PLANT``), so the run ends there: the ticks, beacons and deliveries of that instant
and later never happen, and the recorded arrays hold the ticks simulated (those before it).

What a run is made of is built by :func:`cosim.assembly.assemble` (the plant, the links, the
vehicles' parts of :mod:`cosim.parts`, the recorder); the engine starts one process per role
(the plant; the control ticks, every vehicle's at each tick instant in id order; each vehicle's
beacons), hands every tick and packet to the parts and the :class:`~cosim.parts.Recorder`, and
counts the events it schedules. A ``progress`` callback is called at the start and, from a
last process (priority ``PROGRESS``, after everything else of its instant), every simulated
second, then at the end: it reads nothing and changes nothing of the run.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import simpy
from simpy.core import Environment, StopSimulation

from .assembly import assemble
from .config import Scenario
from .control.base import Observation
from .network.channel import US_PER_S
from .parts import RunTrace, Vehicle

__all__ = ["PLANT", "DELIVERY", "CONTROL", "BEACON", "PROGRESS", "PhasedTimeout", "Simulation",
           "RunTrace"]

PLANT, DELIVERY, CONTROL, BEACON, PROGRESS = 0, 1, 2, 3, 4
"""Same-instant priorities (lower runs first)."""

PROGRESS_EVERY_US = US_PER_S
"""The progress callback is called every simulated second (and at the start and the end)."""


class PhasedTimeout(simpy.events.Event):
    """A timeout that fires after ``delay_us`` with a same-instant ``priority``."""

    def __init__(self, env: Environment, delay_us: int, priority: int, value=None):
        self.env = env
        self.callbacks = []
        self._value = value
        self._ok = True
        self._delay = delay_us
        env.schedule(self, priority, delay_us)


class _Clock:
    """A run's SimPy environment, the number of events the engine has scheduled on it, and
    the instant the run was stopped at (``collision.action = "end"``; None: not stopped)."""

    __slots__ = ("env", "events", "stopped_us")

    def __init__(self) -> None:
        self.env = Environment(initial_time=0)
        self.events = 0
        self.stopped_us: int | None = None

    def timeout(self, delay_us: int, priority: int, value=None) -> PhasedTimeout:
        """Schedule (and count) an event ``delay_us`` from now."""
        self.events += 1
        return PhasedTimeout(self.env, delay_us, priority, value)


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
    platoon : cosim.assembly.Platoon
        What the run is made of.
    vehicles : tuple of Vehicle
        The vehicles' parts, by id.
    links : tuple of Link
        Every directed link of the topology, sorted by (sender, receiver).
    """

    def __init__(self, scenario: Scenario, miqp_dump=None):
        self.sc = scenario
        self.platoon = p = assemble(scenario)
        self.clocks = p.clocks
        self.plant, self.vehicles, self.links = p.plant, p.vehicles, p.links
        self.out_links, self.in_links = p.out_links, p.in_links
        self.gp_fits, self.recorder = p.gp_fits, p.recorder
        self.horizon = scenario.controller.horizon_steps
        self.ts = scenario.timing.control_period_s
        self.miqp_dump = miqp_dump

    # -- processes -------------------------------------------------------------------------

    def _plant_proc(self, clock: _Clock):
        plant, step_us = self.plant, self.clocks.plant_us
        while True:
            yield clock.timeout(step_us, PLANT)
            plant.step()
            if plant.ended_at_s is not None:  # collision.action = "end"
                clock.stopped_us = clock.env.now
                clock.timeout(0, PLANT).callbacks.append(StopSimulation.callback)
                return

    def _control_proc(self, clock: _Clock):
        env, step_us, vehicles = clock.env, self.clocks.control_us, self.vehicles
        yield clock.timeout(0, CONTROL)
        for k in range(self.clocks.n_ticks):
            if k:
                yield clock.timeout(step_us, CONTROL)
            for veh in vehicles:  # every vehicle's tick, in id order
                self._tick(env.now, k, veh)

    def _beacon_proc(self, clock: _Clock, veh: Vehicle):
        i = veh.vehicle
        c = self.clocks
        jitter = self.platoon.jitter[i]
        phase_us = c.beacon_offset_us
        if self.sc.timing.beacon_phase == "random":
            phase_us += self._quantise(jitter.random() * c.beacon_us) % c.beacon_us
        k = 0
        while True:
            t = phase_us + k * c.beacon_us
            if c.beacon_jitter_us:
                t += self._quantise(jitter.random() * c.beacon_jitter_us)
            if t >= c.duration_us:
                return
            self.gp_fits.schedule(t, veh.sender)
            yield clock.timeout(t - clock.env.now, BEACON)
            self._beacon(clock, veh)
            k += 1

    def _progress_proc(self, clock: _Clock, report: Callable[[float], None]):
        while True:
            yield clock.timeout(PROGRESS_EVERY_US, PROGRESS)
            report(clock.env.now / US_PER_S)

    def _quantise(self, t_us: float) -> int:
        """Round a time offset down to the plant step (beacons see the plant's state)."""
        step_us = self.clocks.plant_us
        return int(t_us) // step_us * step_us

    # -- the work at each event ------------------------------------------------------------

    def _tick(self, now_us: int, k: int, veh: Vehicle) -> None:
        i = veh.vehicle
        m = veh.sensor.measure(now_us)
        beliefs = veh.estimator.beliefs(now_us, m)
        rec = self.recorder
        rec.beliefs(k, self.in_links[i], beliefs)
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

    def _beacon(self, clock: _Clock, veh: Vehicle) -> None:
        now = clock.env.now
        i = veh.vehicle
        x, v, a = self.plant.state[i].tolist()
        pkt = veh.sender.beacon(now, x, v, a)
        rec = self.recorder
        for link in self.out_links[i]:
            lat = link.transmit()
            rec.packet(now, i, link.receiver, pkt.seq, lat)
            if lat is not None:
                ev = clock.timeout(lat, DELIVERY, pkt)
                ev.callbacks.append(self.vehicles[link.receiver].estimator.table.deliver_event)

    def seed_independent(self) -> bool:
        """True when no keyed stream of the run has drawn a number (so far): the seed and the
        trial enter a run only through its streams, so such a run's outputs are those of any
        other seed and trial (the study runner replicates it instead of rerunning it)."""
        return self.platoon.streams.untouched()

    # -- run -------------------------------------------------------------------------------

    def run(self, progress: Callable[[float], None] | None = None) -> RunTrace:
        """Run the scenario to its end (or, with ``collision.action = "end"``, to its first
        collision) and return the raw trace.

        Parameters
        ----------
        progress : callable, optional
            Called with the simulated time (s) at the start (0), every simulated second and
            once at the end (with the time the run ended); it must not change the run.
        """
        clock = _Clock()
        env = clock.env
        t0 = time.perf_counter()
        env.process(self._plant_proc(clock))
        env.process(self._control_proc(clock))
        for veh in self.vehicles:
            if self.platoon.beacons[veh.vehicle]:
                env.process(self._beacon_proc(clock, veh))
        if progress is not None:
            progress(0.0)
            env.process(self._progress_proc(clock, progress))
        env.run(until=self.clocks.duration_us)
        wall = time.perf_counter() - t0
        step_us = self.clocks.control_us
        if clock.stopped_us is None:
            n_ticks, ended_at_s, cause = self.clocks.n_ticks, self.sc.duration_s, "duration"
        else:  # the ticks before the stop instant were simulated
            n_ticks = -(-clock.stopped_us // step_us)
            ended_at_s, cause = float(self.plant.ended_at_s), "collision"
        if progress is not None:
            progress(ended_at_s)
        return self.recorder.trace(
            t_s=np.arange(n_ticks) * step_us / US_PER_S, plant=self.plant,
            stale=np.array([veh.estimator.table.stale for veh in self.vehicles]),
            gp_fits=self.gp_fits.fits, gp_failures=self.gp_fits.failures, wall_time_s=wall,
            events=clock.events, ended_at_s=ended_at_s, end_cause=cause,
            seed_independent=self.seed_independent())
