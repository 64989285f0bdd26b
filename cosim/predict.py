"""What a receiver believes about each in-neighbor at a control tick.

For each in-neighbor j, from the newest packet received from j (generated at ``t_gen``, of age
``age = now - t_gen``):

* **fresh** (``age <= fresh_age``; default: one beacon period plus the channel latency): j's
  shared MPC plan shifted by its age, with zero uncertainty (source ``plan``); the plan covers
  ``plan_t + k t_s`` for k = 0..N (k = 0 is the sender's state at the tick that computed it),
  so after the shift its last steps are missing: they are extended with the mean of the GP the
  packet carries (still zero std: the shared plan is treated as certain), or held when there is
  no GP;
* **timeout** (not fresh): the GP carried by the packet forecasts j's speed (mean and std) at
  the horizon times, and j's position integrates the mean speed from the packet's position (the
  paper's double integral; the GP's time origin is the sender's tick that took the last speed
  sample, ``plan_t``, where its position is ``plan_x[0]``) (source ``gp``); without a GP the
  packet is held (source ``hold``, below).

``mode = "hold"`` skips the forecast and always holds the last packet (the linear baseline's
default): its acceleration is held and its speed and position are dead-reckoned over the
packet's age with that acceleration (speed clamped at 0); over the horizon the belief keeps the
speed of now. In every case the belief's positions beyond ``k = 0`` follow the
controllers' forward-Euler model of the believed speeds (``x[k+1] = x[k] + t_s v[k]``).

At t = 0 every receiver holds a packet generated one beacon period earlier with the initial
steady state (the platoon was cruising before the scenario starts), so that the first tick
has beliefs.

With ``clip_speed_at_zero`` (``prediction.clip_speed_at_zero``), forecast speeds are clipped
at 0 m/s wherever a forecast is used (the GP mean of a ``gp`` belief, the GP extension of a
``plan`` belief, :meth:`Predictor.gp_forecast`): a vehicle does not reverse, and a linear-trend
forecast that reaches 0 stays at 0; positions then integrate the clipped speeds.

With the onboard range sensor, the immediate predecessor's belief is **re-anchored** at the
measurement (:meth:`Predictor.reanchor`): its position now is the measured one, its speed
forecast is shifted so that its speed now is the measured one (the forecast's shape is kept),
and its uncertainty is that of the speed change since now. Without any packet from it the
belief is the measurement held (source ``sensor``, :meth:`Predictor.sensed`).
"""

from __future__ import annotations

import math

import numpy as np

from .control.base import Belief
from .network.beacon import Beacon
from .network.channel import US_PER_S
from .vehicle import euler_positions_of_speeds

__all__ = ["Predictor"]


class Predictor:
    """Builds beliefs from packets, caching per (packet, tick) what several receivers share.

    Parameters
    ----------
    horizon_steps : int
        N.
    step_s : float
        The control period t_s (the plan's and the horizon's step).
    fresh_age_s : float
        Largest packet age still considered fresh.
    clip_speed_at_zero : bool
        Clip forecast speeds at 0 m/s (see the module docstring).
    """

    def __init__(self, horizon_steps: int, step_s: float, fresh_age_s: float,
                 clip_speed_at_zero: bool = False):
        self.n = horizon_steps
        self.clip = bool(clip_speed_at_zero)
        self.step_s = step_s
        self.step_us = int(round(step_s * US_PER_S))
        self.fresh_age_us = int(round(fresh_age_s * US_PER_S))
        self._k = np.arange(horizon_steps + 1, dtype=float)
        self._k_ts = self._k * step_s  # the horizon's offsets k t_s
        self._models: dict[tuple[int, int], object] = {}
        self._beliefs: dict[tuple[int, int, str], Belief] = {}
        self._now_us = -1

    # -- public -----------------------------------------------------------------------------

    def belief(self, pkt: Beacon, now_us: int, mode: str = "predict") -> Belief:
        """The belief about ``pkt.sender`` at ``now_us`` from its newest packet ``pkt``."""
        if now_us != self._now_us:
            self._beliefs.clear()
            self._now_us = now_us
            if len(self._models) > 256:
                self._prune_models()
        age_us = now_us - pkt.t_gen_us
        if mode == "hold":
            kind = "hold"
        elif age_us <= self.fresh_age_us:
            kind = "plan"
        elif _has_gp(pkt):
            kind = "gp"
        else:
            kind = "hold"
        key = (pkt.sender, pkt.seq, kind)
        b = self._beliefs.get(key)
        if b is None:
            b = getattr(self, "_" + kind)(pkt, age_us)
            self._beliefs[key] = b
        return b

    def gp_model(self, pkt: Beacon):
        """The GP the packet carries (cached per packet), or ``None`` without one."""
        if not _has_gp(pkt):
            return None
        if pkt.gp is not None:
            return pkt.gp
        key = (pkt.sender, pkt.seq)
        model = self._models.get(key)
        if model is None:
            from .gp import GPModel  # local: the GP module is only needed with GP packets

            m = len(pkt.speed_samples_mps)
            times = (np.arange(m, dtype=float) - (m - 1)) * pkt.sample_period_s
            model = GPModel(times, np.asarray(pkt.speed_samples_mps), gamma_s=pkt.gp_gamma_s,
                            noise_mps=pkt.gp_noise_mps, signal_mps=pkt.gp_signal_mps,
                            mean=pkt.gp_mean)
            self._models[key] = model
        return model

    def gp_forecast(self, pkt: Beacon, times_s: np.ndarray):
        """GP mean and std of the sender's speed ``times_s`` after its last speed sample
        (the tick ``pkt.plan_t_us``); the mean clipped at 0 with ``clip_speed_at_zero``."""
        mean, std = self.gp_model(pkt).predict(times_s)
        return (np.maximum(mean, 0.0) if self.clip else mean), std

    def reanchor(self, b: Belief, x_now_m: float, v_now_mps: float,
                 v_std_now_mps: float = 0.0) -> Belief:
        """``b`` re-anchored at a measurement of the sender now: position ``x_now_m`` and
        speed ``v_now_mps`` (with standard deviation ``v_std_now_mps``).

        The speed forecast keeps its shape, shifted by ``v_now - v[0]`` (clipped at 0 with
        ``clip_speed_at_zero``); positions follow the forward-Euler model from ``x_now``; the
        standard deviation at step k becomes ``sqrt(max(std_k^2 - std_0^2, 0) + v_std_now^2)``
        (the forecast's uncertainty about the change since now, plus the measurement's);
        accelerations and the sender's input are kept.
        """
        v = b.v_mps + (v_now_mps - float(b.v_mps[0]))
        if self.clip:
            v = np.maximum(v, 0.0)
        x = self._euler_positions(float(x_now_m), v)
        std = b.v_std_mps
        std = np.sqrt(np.maximum(std * std - float(std[0]) ** 2, 0.0)
                      + float(v_std_now_mps) ** 2)
        return _belief(b.sender, b.source, b.age_s, x, v, std, np.array(b.a_mps2, dtype=float),
                       b.u_mps2)

    def sensed(self, sender: int, x_now_m: float, v_now_mps: float,
               v_std_now_mps: float = 0.0) -> Belief:
        """The belief about a sender known only through the range sensor: the measured
        position now and the measured speed held over the horizon (source ``sensor``)."""
        v = np.full(self.n + 1, max(float(v_now_mps), 0.0))
        x = self._euler_positions(float(x_now_m), v)
        std = np.full(self.n + 1, float(v_std_now_mps))
        return _belief(sender, "sensor", 0.0, x, v, std, np.zeros(self.n + 1), float("nan"))

    def plan_speeds(self, pkt: Beacon, now_us: int) -> np.ndarray:
        """The shared plan's speeds at now + k t_s (k = 0..N); NaN beyond the plan."""
        j = (now_us - pkt.plan_t_us) / self.step_us + self._k
        return np.interp(j, np.arange(len(pkt.plan_v_mps)), pkt.plan_v_mps, right=np.nan)

    # -- belief kinds ----------------------------------------------------------------------

    def _euler_positions(self, x0: float, v: np.ndarray) -> np.ndarray:
        """Positions at k = 0..N from ``x0`` for the speeds ``v`` (k = 0..N) (forward Euler)."""
        x = np.empty(self.n + 1)
        x[0] = x0
        x[1:] = euler_positions_of_speeds(x0, v[:-1], self.step_s)
        return x

    def _hold(self, pkt: Beacon, age_us: int) -> Belief:
        # constant-acceleration dead reckoning of the last packet over its age (speed clamped
        # at 0): holding the speed itself would hand the controller a speed one beacon period
        # old even with ideal communication
        age_s = age_us / US_PER_S
        a = pkt.a_mps2
        v_now = pkt.v_mps + a * age_s
        if v_now >= 0.0:
            x_now = pkt.x_m + pkt.v_mps * age_s + 0.5 * a * age_s * age_s
        else:  # stopped during the age
            x_now = pkt.x_m + (0.5 * pkt.v_mps * pkt.v_mps / -a if a < 0.0 else 0.0)
            v_now = 0.0
        v = np.full(self.n + 1, v_now)
        x = self._euler_positions(x_now, v)
        return _belief(pkt.sender, "hold", age_s, x, v, np.zeros(self.n + 1),
                       np.full(self.n + 1, float(a)), pkt.u_mps2)

    def _plan(self, pkt: Beacon, age_us: int) -> Belief:
        full_v = np.asarray(pkt.plan_v_mps)
        last = len(full_v) - 1
        shift_us = age_us + pkt.t_gen_us - pkt.plan_t_us
        j = shift_us / self.step_us + self._k  # the shifted steps of the plan
        grid = np.arange(len(full_v), dtype=float)
        v = np.interp(j, grid, full_v, right=np.nan)
        a = np.interp(j, grid, pkt.plan_a_mps2, right=np.nan)
        # position now: on the sender's own (Euler, piecewise-linear) predicted path
        if j[0] <= last:
            x0 = float(np.interp(j[0], grid, pkt.plan_x_m))
        else:
            x0 = pkt.plan_x_m[-1] + (j[0] - last) * self.step_s * full_v[-1]
        missing = np.isnan(v)
        if missing.any():
            if _has_gp(pkt):
                ext = self._gp_mean(pkt, j[missing] * self.step_s)
                v[missing] = np.maximum(ext, 0.0) if self.clip else ext
            else:
                v[missing] = full_v[-1]
            a[missing] = _forward_difference(v, self.step_s)[missing]
        x = self._euler_positions(x0, v)
        return _belief(pkt.sender, "plan", age_us / US_PER_S, x, v, np.zeros(self.n + 1), a,
                       pkt.u_mps2)

    def _gp(self, pkt: Beacon, age_us: int) -> Belief:
        model = self.gp_model(pkt)
        q = (age_us + pkt.t_gen_us - pkt.plan_t_us) / US_PER_S + self._k_ts
        mean, std, x0 = model.speed_and_start(q, pkt.plan_x_m[0])
        if self.clip and mean.min() < 0.0:
            if mean[0] < 0.0:
                # stopped before now: the position integrates the clipped mean speed from
                # the GP's time origin (numerically, on a fine grid)
                t = np.linspace(0.0, float(q[0]), 65)
                vt = np.maximum(model.mean_speed(t), 0.0)
                x0 = float(pkt.plan_x_m[0]) + float(np.sum(0.5 * (vt[1:] + vt[:-1])
                                                           * np.diff(t)))
            mean = np.maximum(mean, 0.0)
        x = self._euler_positions(x0, mean)
        a = _forward_difference(mean, self.step_s)
        return _belief(pkt.sender, "gp", age_us / US_PER_S, x, mean, std, a, pkt.u_mps2)

    def _gp_mean(self, pkt: Beacon, times_s: np.ndarray) -> np.ndarray:
        """The GP's mean speed at ``times_s`` (as ``gp_forecast(...)[0]``, without the std)."""
        return self.gp_model(pkt).mean_speed(times_s)

    def _prune_models(self) -> None:
        newest: dict[int, int] = {}
        for s, q in self._models:
            newest[s] = max(newest.get(s, q), q)
        self._models = {k: m for k, m in self._models.items() if k[1] >= newest[k[0]] - 50}


def _has_gp(pkt: Beacon) -> bool:
    """``pkt.has_gp`` (the packet carries GP hyper-parameters)."""
    return math.isfinite(pkt.gp_gamma_s)


def _forward_difference(v: np.ndarray, step_s: float) -> np.ndarray:
    """Accelerations (v[k+1] - v[k]) / step, the last one repeated (0 for a single speed)."""
    a = np.empty(len(v))
    a[:-1] = (v[1:] - v[:-1]) / step_s
    a[-1] = a[-2] if len(v) > 1 else 0.0
    return a


def _belief(sender: int, source: str, age_s: float, x: np.ndarray, v: np.ndarray,
            std: np.ndarray, a: np.ndarray, u: float) -> Belief:
    """A :class:`Belief` on arrays made here (float, owned by nobody else): they are frozen in
    place instead of copied (``Belief.create`` copies)."""
    for arr in (x, v, std, a):
        arr.setflags(write=False)
    return Belief(int(sender), source, float(age_s), x, v, std, a, float(u))


def fresh_age_s(scenario, latency_p95_s) -> float:
    """The largest packet age still fresh (the :class:`Predictor`'s ``fresh_age_s``).

    ``prediction.fresh_age_s`` when set; with -1 (automatic, the default): the newest packet
    one can expect is at most one beacon period (plus jitter) old when it arrives, and the
    largest link's 95th-percentile latency is allowed on top.

    Parameters
    ----------
    scenario : cosim.config.Scenario
        The scenario (its ``prediction`` and ``timing`` sections).
    latency_p95_s : iterable of float
        Every link's 95th-percentile latency (s); none: no latency allowed.
    """
    fresh = scenario.prediction.fresh_age_s
    if fresh != -1.0:
        return fresh
    tm = scenario.timing
    return tm.beacon_period_s + tm.beacon_jitter_s + max(latency_p95_s, default=0.0)
