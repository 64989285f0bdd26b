"""The SimPy engine: plant, control ticks, beacon timers and per-link delivery.

The clock is an integer number of microseconds. Events at the same instant run in this order
(SimPy orders its queue by time, then priority, then insertion; we give each kind of event its
own priority):

1. ``PLANT``: the plant advances one exact-integration step to the instant;
2. ``DELIVERY``: packets arriving at the instant enter the receivers' tables;
3. ``CONTROL``: every vehicle's control tick (beliefs from the tables -> controller -> input);
4. ``BEACON``: beacons leave (right after the sender's tick, carrying the plan just computed)
   and are handed to each out-link, which decides loss and latency.

Consequences: a packet that arrives at or before a tick is visible to that tick; with zero
latency, a follower at tick k uses the plans its predecessors computed at tick k-1 (their
beacon left after the ticks of instant k-1 and arrived at that same instant, after the ticks).
Within one priority, vehicles run in id order.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import simpy
from simpy.core import Environment

from . import rng
from .config import ConfigError, Scenario
from .control import make_follower
from .control.base import Observation
from .control.leader_mpc import make_leader
from .leader import make_profile
from .network.beacon import Beacon, PacketTable
from .network.channel import US_PER_S, Link, make_link
from .predict import Predictor
from .topology import in_neighbors, load_topology
from .vehicle import Plant, PlantParams

__all__ = ["PLANT", "DELIVERY", "CONTROL", "BEACON", "PhasedTimeout", "Simulation", "RunTrace"]

PLANT, DELIVERY, CONTROL, BEACON = 0, 1, 2, 3
"""Same-instant priorities (lower runs first)."""

SOURCE_CODES = {"plan": 1, "gp": 2, "hold": 3, "none": 4}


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


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass
class RunTrace:
    """Raw arrays recorded by a run; :mod:`cosim.results` turns them into tables."""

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
    source: np.ndarray         # (K, n_links) int8: belief source per link and tick
    aoi_s: np.ndarray          # (K, n_links): age of the newest packet at each tick
    packets: list[tuple]       # (t_send_us, sender, receiver, seq, delivered, latency_us)
    stale: np.ndarray          # (n,) out-of-order arrivals ignored per receiver
    min_gap_m: np.ndarray      # (n,) true minimum gap at plant-step resolution
    collisions: np.ndarray     # (n,) collision onsets (true gap <= 0)
    collision_time_s: np.ndarray
    gp_fits: int
    gp_failures: int
    wall_time_s: float
    events: int
    predictions: list | None = None


def _events_scheduled(env: Environment) -> int:
    """Events scheduled so far (SimPy numbers them with a counter); -1 if unavailable."""
    counter = getattr(env, "_eid", None)
    return next(counter) if counter is not None else -1


class Simulation:
    """One run of a scenario. Build, then :meth:`run` once.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    miqp_dump : object, optional
        A sink with ``offer(vehicle, tick, controller)`` called after each follower tick, used
        by ``cosim run --dump-miqp``.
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
        if self.step_us % self.plant_us:
            raise ConfigError("timing.plant_step_s must divide timing.control_period_s",
                              "timing.plant_step_s")
        if self.offset_us % self.plant_us:
            raise ConfigError("timing.beacon_offset_s must be a multiple of "
                              "timing.plant_step_s", "timing.beacon_offset_s")
        self.n_ticks = -(-self.duration_us // self.step_us)
        self.horizon = sc.controller.horizon_steps
        self.ts = tm.control_period_s
        self.profile = make_profile(sc.leader, pl.speed_max_mps)
        self.graph = load_topology(sc.topology, n)
        self.in_nb = [in_neighbors(self.graph, i) for i in range(n)]
        self.miqp_dump = miqp_dump

        v0 = self.profile.initial_speed_mps
        gap0 = pl.headway_s * v0 + pl.standstill_m
        x0 = -np.arange(n) * (gap0 + pl.length_m)
        self.plant = Plant(x0, np.full(n, v0), np.zeros(n),
                           PlantParams(driveline_bandwidth_per_s=pl.driveline_bandwidth_per_s,
                                       length_m=pl.length_m), tm.plant_step_s)

        self.controllers = [make_leader(sc, self.profile)] + [
            make_follower(sc, i, self.in_nb[i]) for i in range(1, n)]
        self.modes = ["predict"] * n
        if sc.controller.name == "linear" and not sc.controller.linear.use_beliefs:
            self.modes = ["predict"] + ["hold"] * (n - 1)

        # links, keyed streams
        self.links: list[Link] = []
        self.out_links: list[list[Link]] = [[] for _ in range(n)]
        for s, r in sorted(self.graph.edges):
            attrs = self.graph.edges[s, r]
            link = make_link(sc.channel, s, r, attrs,
                             rng.stream(sc.seed, sc.trial, "loss", s, r),
                             rng.stream(sc.seed, sc.trial, "latency", s, r),
                             distance_m=float(abs(x0[s] - x0[r])))
            self.links.append(link)
            self.out_links[s].append(link)
        self.link_index = {(lk.sender, lk.receiver): i for i, lk in enumerate(self.links)}
        # per receiver: (in-neighbour, link index), in in-neighbour order (the tick's hot loop)
        self._in_links = [[(j, self.link_index[(j, i)]) for j in self.in_nb[i]]
                          for i in range(n)]
        self.tables = [PacketTable() for _ in range(n)]

        fresh = sc.prediction.fresh_age_s
        if fresh == -1.0:
            # the newest packet one can expect is at most one beacon period (plus jitter) old
            # when it arrives; allow the largest link's 95th-percentile latency on top
            worst = max((lk.latency.p95_s for lk in self.links), default=0.0)
            fresh = tm.beacon_period_s + tm.beacon_jitter_s + worst
        self.predictor = Predictor(self.horizon, self.ts, fresh)

        # per-vehicle state
        m = self.n_samples = sc.gp.samples
        self.u_prev = np.zeros(n)
        self.last_tick_us = [0] * n
        self.samples = [_readonly(np.full(m, v0)) for _ in range(n)]
        self.plan_arrays: list[tuple[np.ndarray, ...]] = [()] * n
        self.pred_rows: list | None = [] if sc.output.predictions else None
        self.seq = [0] * n
        self.gp_params = [self._initial_gp() for _ in range(n)]
        self.gp_fitted_at = [-1] * n
        self.gp_models: list = [None] * n
        self.beacon_due: dict[int, list[int]] = {}
        self.gp_fits = 0
        self.gp_failures = 0
        self._gp_fitter = None
        self._alloc_trace()
        self._initial_packets(v0)

    # -- set-up helpers --------------------------------------------------------------------

    def _initial_gp(self) -> tuple[float, float, float]:
        g = self.sc.gp
        if not g.enabled:
            return (float("nan"),) * 3
        return (g.gamma_init_s, g.noise_init_mps, g.signal_mps)

    def _alloc_trace(self) -> None:
        k, n = self.n_ticks, self.n
        z = lambda dt=float: np.zeros((k, n), dtype=dt)  # noqa: E731
        self.rec = dict(x_m=z(), v_mps=z(), a_mps2=z(), u_mps2=z(), eb=z(bool),
                        solved=np.ones((k, n), bool), nodes=z(), qp_solves=z(),
                        node_limit=z(bool), events_active=z(bool), solve_time_s=z())
        self.rec_source = np.zeros((k, len(self.links)), dtype=np.int8)
        self.rec_aoi = np.full((k, len(self.links)), np.nan)
        self.packets: list[tuple] = []

    def _initial_packets(self, v0: float) -> None:
        """Every receiver holds a steady-state packet from one beacon period before t = 0."""
        t_gen = -self.beacon_us
        for s in range(self.n):
            x = float(self.plant.x_m[s]) - v0 * self.beacon_us / US_PER_S
            xs = x + self.ts * v0 * np.arange(self.horizon + 1)
            g = self.gp_params[s]
            flat = _readonly(np.full(self.horizon + 1, v0))
            pkt = Beacon(sender=s, seq=-1, t_gen_us=t_gen, x_m=x, v_mps=v0, a_mps2=0.0,
                         u_mps2=0.0, speed_samples_mps=self.samples[s],
                         sample_period_s=self.ts, gp_gamma_s=g[0], gp_noise_mps=g[1],
                         gp_signal_mps=g[2], gp_mean=self.sc.gp.mean, plan_t_us=t_gen,
                         plan_x_m=_readonly(xs), plan_v_mps=flat,
                         plan_a_mps2=_readonly(np.zeros(self.horizon + 1)), plan_step_s=self.ts)
            for link in self.out_links[s]:
                self.tables[link.receiver].latest[s] = pkt

    # -- processes -------------------------------------------------------------------------

    def _plant_proc(self, env):
        plant = self.plant
        while True:
            yield PhasedTimeout(env, self.plant_us, PLANT)
            plant.step()

    def _control_proc(self, env, i: int):
        yield PhasedTimeout(env, 0, CONTROL)
        for k in range(self.n_ticks):
            if k:
                yield PhasedTimeout(env, self.step_us, CONTROL)
            self._tick(env.now, k, i)

    def _beacon_proc(self, env, i: int):
        if not self.out_links[i] and not self.sc.output.predictions:
            return
        tm = self.sc.timing
        jitter = rng.stream(self.sc.seed, self.sc.trial, "jitter", i)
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
            self.beacon_due.setdefault(t, []).append(i)
            yield PhasedTimeout(env, t - env.now, BEACON)
            self._beacon(env, i)
            k += 1

    def _quantise(self, t_us: float) -> int:
        """Round a time offset down to the plant step (beacons see the plant's state)."""
        return int(t_us) // self.plant_us * self.plant_us

    # -- the work at each event ------------------------------------------------------------

    def _tick(self, now_us: int, k: int, i: int) -> None:
        plant = self.plant
        x, v, a = plant.state[i].tolist()
        latest = self.tables[i].latest
        predictor, mode = self.predictor, self.modes[i]
        rec_source, rec_aoi = self.rec_source[k], self.rec_aoi[k]
        beliefs = {}
        for j, li in self._in_links[i]:
            pkt = latest.get(j)
            if pkt is None:
                continue
            b = predictor.belief(pkt, now_us, mode)
            beliefs[j] = b
            rec_source[li] = SOURCE_CODES[b.source]
            rec_aoi[li] = (now_us - pkt.t_gen_us) / US_PER_S
        obs = Observation(now_us / US_PER_S, i, x, v, a, float(self.u_prev[i]), beliefs)
        cmd = self.controllers[i].tick(obs)
        u = float(cmd.u_mps2)
        plant.u_mps2[i] = u
        self.u_prev[i] = u
        self.last_tick_us[i] = now_us
        samples = np.empty(self.n_samples)
        samples[:-1] = self.samples[i][1:]
        samples[-1] = v
        self.samples[i] = _readonly(samples)
        plan = np.empty((3, self.horizon + 1))
        plan[:, 0] = x, v, a
        plan[0, 1:] = cmd.plan_x_m
        plan[1, 1:] = cmd.plan_v_mps
        plan[2, 1:] = cmd.plan_a_mps2
        self.plan_arrays[i] = (_readonly(plan[0]), _readonly(plan[1]), _readonly(plan[2]))
        if self.pred_rows is not None:
            self._record_predictions(now_us, k, i)
        rec = self.rec
        rec["x_m"][k, i] = x
        rec["v_mps"][k, i] = v
        rec["a_mps2"][k, i] = a
        rec["u_mps2"][k, i] = u
        rec["eb"][k, i] = cmd.eb
        rec["solved"][k, i] = cmd.solved
        info = cmd.info
        if info:
            get = info.get
            rec["nodes"][k, i] = get("nodes", 0.0)
            rec["qp_solves"][k, i] = get("qp_solves", 0.0)
            rec["node_limit"][k, i] = bool(get("node_limit", 0.0))
            rec["events_active"][k, i] = bool(get("events_active", 0.0))
            rec["solve_time_s"][k, i] = get("solve_time_s", 0.0)
        if self.miqp_dump is not None and i > 0:
            self.miqp_dump.offer(i, k, self.controllers[i])

    def _record_predictions(self, now_us: int, k: int, i: int) -> None:
        """Forecasts of every in-neighbor for steps 1..N, GP and shared plan (Fig. 3)."""
        steps = np.arange(1, self.horizon + 1) * self.ts
        for j in self.in_nb[i]:
            pkt = self.tables[i].latest.get(j)
            if pkt is None:
                continue
            plan = self.predictor.plan_speeds(pkt, now_us)[1:]
            if pkt.has_gp:
                mean, std = self.predictor.gp_forecast(
                    pkt, (now_us - pkt.plan_t_us) / US_PER_S + steps)
            else:
                mean = std = np.full(self.horizon, np.nan)
            src = int(self.rec_source[k, self.link_index[(j, i)]])
            self.pred_rows.append((k, i, j, (now_us - pkt.t_gen_us) / US_PER_S, src, plan,
                                   mean, std))

    def _fit_due(self, now_us: int) -> None:
        """Fit the GPs of every vehicle beaconing at this instant, in one batch."""
        due = self.beacon_due.pop(now_us, [])
        if not due or not self.sc.gp.enabled:
            return
        g = self.sc.gp
        if self._gp_fitter is None:
            from .gp import GPFitter  # the GP module is only needed when the GP is on

            m = g.samples
            self._gp_fitter = GPFitter(
                (np.arange(m, dtype=float) - (m - 1)) * self.ts, mean=g.mean,
                learn_signal=g.learn_signal, signal_mps=g.signal_mps,
                gamma_init_s=g.gamma_init_s, noise_init_mps=g.noise_init_mps,
                gamma_bounds_s=tuple(g.gamma_bounds_s),
                noise_bounds_mps=tuple(g.noise_bounds_mps), max_iter=g.max_iter,
                **({} if g.seed_grid else {"grid_points": None}))
        speeds = np.stack([self.samples[i] for i in due])
        n_par = 3 if g.learn_signal else 2
        init = np.array([self.gp_params[i][:n_par] for i in due], dtype=float)
        fit = self._gp_fitter.fit_batch(speeds, init)
        params = np.asarray(fit.params)
        for row, i in enumerate(due):
            p = params[row]
            self.gp_params[i] = (float(p[0]), float(p[1]),
                                 float(p[2]) if n_par == 3 else g.signal_mps)
            self.gp_models[i] = fit.model(row)
            self.gp_fitted_at[i] = now_us
        self.gp_fits += len(due)
        self.gp_failures += int(np.sum(~np.asarray(fit.ok)))

    def _beacon(self, env, i: int) -> None:
        now = env.now
        if self.gp_fitted_at[i] != now:
            self._fit_due(now)
        x, v, a = self.plant.state[i].tolist()
        t_plan = self.last_tick_us[i]
        plan = self.plan_arrays[i]
        g = self.gp_params[i]
        pkt = Beacon(sender=i, seq=self.seq[i], t_gen_us=now, x_m=x, v_mps=v, a_mps2=a,
                     u_mps2=float(self.u_prev[i]),
                     speed_samples_mps=self.samples[i], sample_period_s=self.ts,
                     gp_gamma_s=g[0], gp_noise_mps=g[1], gp_signal_mps=g[2],
                     gp_mean=self.sc.gp.mean, plan_t_us=t_plan, plan_x_m=plan[0],
                     plan_v_mps=plan[1], plan_a_mps2=plan[2], plan_step_s=self.ts,
                     gp=self.gp_models[i])
        self.seq[i] += 1
        for link in self.out_links[i]:
            lat = link.transmit()
            self.packets.append((now, i, link.receiver, pkt.seq, lat))
            if lat is not None:
                ev = PhasedTimeout(env, lat, DELIVERY, pkt)
                ev.callbacks.append(self.tables[link.receiver].deliver_event)

    # -- run -------------------------------------------------------------------------------

    def run(self) -> RunTrace:
        """Run the scenario to its end and return the raw trace."""
        env = Environment(initial_time=0)
        t0 = time.perf_counter()
        env.process(self._plant_proc(env))
        for i in range(self.n):
            env.process(self._control_proc(env, i))
        for i in range(self.n):
            env.process(self._beacon_proc(env, i))
        env.run(until=self.duration_us)
        wall = time.perf_counter() - t0
        r = self.rec
        return RunTrace(
            t_s=np.arange(self.n_ticks) * self.step_us / US_PER_S,
            x_m=r["x_m"], v_mps=r["v_mps"], a_mps2=r["a_mps2"], u_mps2=r["u_mps2"],
            eb=r["eb"], solved=r["solved"], nodes=r["nodes"], qp_solves=r["qp_solves"],
            node_limit=r["node_limit"], events_active=r["events_active"],
            solve_time_s=r["solve_time_s"], links=[(lk.sender, lk.receiver) for lk in self.links],
            source=self.rec_source, aoi_s=self.rec_aoi, packets=self.packets,
            stale=np.array([t.stale for t in self.tables]),
            min_gap_m=self.plant.min_gap_m.copy(), collisions=self.plant.collisions.copy(),
            collision_time_s=self.plant.collision_time_s.copy(), gp_fits=self.gp_fits,
            gp_failures=self.gp_failures, wall_time_s=wall, events=_events_scheduled(env),
            predictions=self.pred_rows)
