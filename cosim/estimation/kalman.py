"""A Kalman filter of one vehicle's longitudinal state: position, speed and acceleration.

The model is **jerk-driven** (the continuous white-noise-jerk or "Wiener-process acceleration"
model of Bar-Shalom, Li and Kirubarajan, *Estimation with Applications to Tracking and
Navigation*, Wiley 2001, Sec. 6.2.3): the state ``s = (x, v, a)`` obeys ``x' = v, v' = a,
a' = j_in(t) + w(t)`` with ``w`` white noise of power spectral density ``q`` (m^2/s^5). Why
jerk-driven and not constant acceleration: a vehicle's acceleration is its driveline's lagged
response to an input that changes every control period, so the acceleration is the state that
wanders; the constant-acceleration model (white acceleration increments per step) would make the
process noise depend on the step length, which here varies (readings, packets and ticks arrive
at unrelated instants).

The known input ``j_in`` is the forecast's jerk: over an interval ``[t0, t1]`` the forecast's
acceleration change ``(a_f(t1) - a_f(t0)) / (t1 - t0)`` (the sender's shared plan, then the mean
of the GP it sent), so that between measurements the mean follows the forecast's shape from the
filtered state. The forecast's own uncertainty enters as extra process noise on the speed: the
increase of its speed variance over the interval (the GP's predictive variance; zero for a plan),
spread as white acceleration noise over the interval.

The mean follows a path a vehicle can drive: its acceleration starts and ends inside
``[a_min, a_max]``, and when its speed reaches 0 it stays where it stopped (no reversing; at
standstill its acceleration is not negative). Position, speed and acceleration stay
consistent with each other, which matters with precise readings: a mean whose speed was
clipped at 0 while its position went on backwards gave every reading of a stopped vehicle an
innovation that the gain turned into an oscillation of growing size. The covariance is
propagated linearly (it stays an upper bound of the spread: the projection only moves the mean
towards the feasible set).

Measurements are linear in the state: a range reading of the vehicle ahead measures ``(x, v)``
(the gap plus the ego's own position and length, the range rate plus the ego's speed: the ego's
own state is exact, design decision 2); a packet measures the sender's ``(x, v, a)`` at its
generation time, which the sender knows exactly (a small noise keeps the update well posed).

:class:`Track` holds one vehicle's estimate with a short history of its posteriors, so that a
measurement that arrives late (a delayed packet generated before readings already fused) is
fused at its own time and the later readings are fused again after it: the result equals the
in-order filter's.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Gaussian", "jerk_transition", "jerk_process_noise", "predict", "update",
           "Forecast", "Track", "nees", "chi2_interval", "H_POS_SPEED", "H_STATE"]

US_PER_S = 1_000_000


@dataclass(frozen=True, slots=True)
class Gaussian:
    """A state estimate: mean ``(x, v, a)`` (m, m/s, m/s^2) and its 3 x 3 covariance."""

    mean: np.ndarray
    cov: np.ndarray

    @classmethod
    def of(cls, mean, cov) -> Gaussian:
        m = np.array(mean, dtype=float)
        c = np.array(cov, dtype=float)
        m.setflags(write=False)
        c.setflags(write=False)
        return cls(m, c)

    @property
    def std(self) -> np.ndarray:
        """The marginal standard deviations of x, v, a."""
        return np.sqrt(np.diag(self.cov))


def jerk_transition(dt_s: float) -> np.ndarray:
    """The state transition F over ``dt_s`` (constant acceleration between jerks)."""
    t = dt_s
    return np.array([[1.0, t, 0.5 * t * t], [0.0, 1.0, t], [0.0, 0.0, 1.0]])


def jerk_process_noise(dt_s: float, jerk_psd: float) -> np.ndarray:
    """The process noise Q over ``dt_s`` of white jerk with power spectral density ``jerk_psd``
    (m^2/s^5): the integral of F(s) (0, 0, 1)' q (0, 0, 1) F(s)' over the interval."""
    t = dt_s
    t2 = t * t
    t3 = t2 * t
    return jerk_psd * np.array([[t3 * t2 / 20.0, t2 * t2 / 8.0, t3 / 6.0],
                                [t2 * t2 / 8.0, t3 / 3.0, t2 / 2.0],
                                [t3 / 6.0, t2 / 2.0, t]])


def _speed_noise(dt_s: float, speed_var: float) -> np.ndarray:
    """Process noise adding ``speed_var`` to the speed over ``dt_s`` as white acceleration
    noise (its position part follows: dt^2/3 and dt/2 of it)."""
    t = dt_s
    return speed_var * np.array([[t * t / 3.0, t / 2.0, 0.0], [t / 2.0, 1.0, 0.0],
                                 [0.0, 0.0, 0.0]])


def _stop_time(v0: float, a0: float, jerk: float, dt_s: float) -> float | None:
    """The first instant in ``[0, dt_s]`` at which ``v0 + a0 t + jerk t^2 / 2`` reaches 0
    (``v0 >= 0``), or None when the speed stays positive."""
    if v0 <= 0.0:
        return 0.0 if (a0 < 0.0 or (a0 == 0.0 and jerk < 0.0)) else None
    c2, c1 = 0.5 * jerk, a0
    if abs(c2) * dt_s < 1e-12 * max(abs(c1), 1e-12):
        t = -v0 / c1 if c1 < 0.0 else math.inf
        return t if t <= dt_s else None
    disc = c1 * c1 - 4.0 * c2 * v0
    if disc < 0.0:
        return None
    r = math.sqrt(disc)
    roots = sorted(((-c1 - r) / (2.0 * c2), (-c1 + r) / (2.0 * c2)))
    return next((t for t in roots if 0.0 <= t <= dt_s), None)


def _physical_mean(mean: np.ndarray, dt_s: float, jerk: float,
                   accel_bounds: tuple[float, float]) -> np.ndarray:
    """The mean ``dt_s`` later along a path a vehicle can drive (see the module docstring):
    the acceleration starts and ends inside its limits, and a vehicle whose speed reaches 0
    stays at the point where it stopped."""
    lo, hi = accel_bounds
    x0, v0 = float(mean[0]), max(float(mean[1]), 0.0)
    a0 = min(max(float(mean[2]), lo), hi)
    a1 = min(max(a0 + jerk * dt_s, lo), hi)
    ts = _stop_time(v0, a0, jerk, dt_s)
    t = dt_s if ts is None else ts
    x = x0 + v0 * t + 0.5 * a0 * t * t + jerk * t * t * t / 6.0
    if ts is None:
        return np.array([x, v0 + a0 * t + 0.5 * jerk * t * t, a1])
    return np.array([x, 0.0, max(a1, 0.0)])


def predict(g: Gaussian, dt_s: float, jerk_psd: float, *, jerk_in: float = 0.0,
            speed_var: float = 0.0, accel_bounds: tuple[float, float] = (-math.inf, math.inf)
            ) -> Gaussian:
    """The estimate ``dt_s`` later (see the module docstring).

    Parameters
    ----------
    g : Gaussian
        The estimate now.
    dt_s : float
        The interval (>= 0).
    jerk_psd : float
        Power spectral density of the unknown jerk (m^2/s^5).
    jerk_in : float
        The known (forecast) jerk over the interval (m/s^3).
    speed_var : float
        The forecast's speed-variance increase over the interval (m^2/s^2, >= 0).
    accel_bounds : (float, float)
        The vehicle's acceleration limits (the mean is projected onto them).
    """
    if dt_s <= 0.0:
        return g
    f = jerk_transition(dt_s)
    mean = _physical_mean(g.mean, dt_s, jerk_in, accel_bounds)
    cov = f @ g.cov @ f.T + jerk_process_noise(dt_s, jerk_psd)
    if speed_var > 0.0:
        cov = cov + _speed_noise(dt_s, speed_var)
    return Gaussian.of(mean, 0.5 * (cov + cov.T))


def update(g: Gaussian, z: np.ndarray, h: np.ndarray, r: np.ndarray) -> tuple[Gaussian, float]:
    """The estimate after measuring ``z = h s + noise(0, r)``, and the measurement's normalised
    innovation squared (NIS, chi-square with len(z) degrees of freedom if the filter is
    consistent). Joseph form (the covariance stays symmetric positive definite)."""
    innov = z - h @ g.mean
    s = h @ g.cov @ h.T + r
    k = np.linalg.solve(s, h @ g.cov).T  # = P h' S^-1 (S and P symmetric)
    mean = g.mean + k @ innov
    ikh = np.eye(3) - k @ h
    cov = ikh @ g.cov @ ikh.T + k @ r @ k.T
    nis = float(innov @ np.linalg.solve(s, innov))
    return Gaussian.of(mean, 0.5 * (cov + cov.T)), nis


H_POS_SPEED = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""A range reading measures position and speed."""
H_STATE = np.eye(3)
"""A packet measures the whole state."""


class Forecast:
    """What a packet says its sender will do: its acceleration and the variance of its speed
    at absolute times (a plan, then a GP). Subclasses override :meth:`accel` and
    :meth:`speed_var`; the base forecast is "no knowledge": zero known jerk, zero variance
    (the jerk noise alone)."""

    def accel(self, t_us: int) -> float:
        """The forecast acceleration at ``t_us`` (only its changes are used)."""
        return 0.0

    def speed_var(self, t_us: int) -> float:
        """The forecast's speed variance at ``t_us`` (only its increases are used)."""
        return 0.0

    def covers(self, t_us: int) -> bool:
        """Whether the forecast knows what the vehicle does up to ``t_us`` (a shared plan
        does, over its steps); beyond, the track's larger unknown-jerk noise applies."""
        return False


@dataclass(frozen=True, slots=True)
class _Entry:
    t_us: int
    kind: str  # "reading" or "packet"
    z: np.ndarray
    r: np.ndarray
    forecast: Forecast | None  # the packet's forecast (None for readings)
    post: Gaussian | None  # None until fused


class Track:
    """One vehicle's state estimate, fusing measurements that may arrive late.

    Parameters
    ----------
    jerk_psd : float
        Power spectral density of the unknown jerk (m^2/s^5) while a forecast covers the
        interval (:meth:`Forecast.covers`).
    accel_bounds : (float, float)
        The tracked vehicle's acceleration limits (m/s^2).
    jerk_psd_unknown : float, optional
        The same without a forecast covering the interval (default: ``jerk_psd``).
    history_s : float
        How far back a late measurement is fused at its own time; an older one is fused
        only if it is a packet newer than every packet fused so far (it then restarts the
        track at its time, and the readings held after it are fused again).

    Attributes
    ----------
    nis : dict of (int, str) to float
        The NIS of every fusion, by ``(t_us, kind)`` (a re-fusion replaces its value).
    """

    def __init__(self, jerk_psd: float, accel_bounds: tuple[float, float] = (-math.inf, math.inf),
                 history_s: float = 2.0, jerk_psd_unknown: float | None = None):
        self.jerk_psd = float(jerk_psd)
        self.jerk_psd_unknown = float(jerk_psd if jerk_psd_unknown is None else jerk_psd_unknown)
        self.accel_bounds = (float(accel_bounds[0]), float(accel_bounds[1]))
        self.history_us = int(round(history_s * US_PER_S))
        self._entries: list[_Entry] = []
        self._times: list[int] = []
        self._newest_packet_us: int | None = None
        self.nis: dict[tuple[int, str], float] = {}

    # -- queries -------------------------------------------------------------------------

    @property
    def started(self) -> bool:
        """Whether anything was fused yet."""
        return bool(self._entries)

    @property
    def last_t_us(self) -> int | None:
        """Time of the newest fused measurement."""
        return self._times[-1] if self._times else None

    def forecast_at(self, i: int) -> Forecast:
        """The forecast in force after entry ``i``: the newest packet's up to it."""
        for e in reversed(self._entries[: i + 1]):
            if e.forecast is not None:
                return e.forecast
        return Forecast()

    def last(self) -> tuple[int, Gaussian]:
        """The newest fused measurement's time and the posterior there."""
        if not self._entries:
            raise ValueError("the track has no measurement yet")
        return self._times[-1], self._entries[-1].post

    def estimate(self, t_us: int) -> Gaussian:
        """The estimate at ``t_us`` (>= the newest fused measurement's time)."""
        if not self._entries:
            raise ValueError("the track has no measurement yet")
        i = len(self._entries) - 1
        return self._predict(self._entries[i].post, self._times[i], t_us, self.forecast_at(i))

    # -- fusion ----------------------------------------------------------------------------

    def add_reading(self, t_us: int, z, r) -> None:
        """Fuse a range reading ``z = (x_m, v_mps)`` with noise covariance ``r`` (2 x 2)."""
        self._add(_Entry(int(t_us), "reading", np.asarray(z, dtype=float),
                         np.asarray(r, dtype=float), None, None))

    def add_packet(self, t_gen_us: int, z, r, forecast: Forecast) -> bool:
        """Fuse a packet: the sender's state ``z = (x, v, a)`` at ``t_gen_us`` with noise
        covariance ``r`` (3 x 3) and what it forecasts. A packet not newer than the newest
        packet fused is ignored (that one is an exact state of a later time); returns whether
        it was fused."""
        t = int(t_gen_us)
        if self._newest_packet_us is not None and t <= self._newest_packet_us:
            return False
        self._newest_packet_us = t
        self._add(_Entry(t, "packet", np.asarray(z, dtype=float), np.asarray(r, dtype=float),
                         forecast, None))
        return True

    def _add(self, e: _Entry) -> None:
        i = bisect.bisect_right(self._times, e.t_us)
        later = self._entries[i:]
        del self._entries[i:]
        del self._times[i:]
        if i == 0 and e.kind == "reading" and later:
            # older than everything held: nothing to fuse it after; a reading that old
            # carries nothing the held packet does not
            self._entries.extend(later)
            self._times.extend(x.t_us for x in later)
            return
        self._fuse(e)
        for x in later:  # fused again after the late measurement
            self._fuse(x)
        self._trim()

    def _fuse(self, e: _Entry) -> None:
        if self._entries:
            i = len(self._entries) - 1
            prior = self._predict(self._entries[i].post, self._times[i], e.t_us,
                                  self.forecast_at(i))
        else:
            prior = _vague(e)
        h = H_STATE if e.kind == "packet" else H_POS_SPEED
        post, nis = update(prior, e.z, h, e.r)
        self.nis[(e.t_us, e.kind)] = nis
        self._entries.append(_Entry(e.t_us, e.kind, e.z, e.r, e.forecast, post))
        self._times.append(e.t_us)

    def _predict(self, g: Gaussian, t0_us: int, t1_us: int, fc: Forecast) -> Gaussian:
        if t1_us <= t0_us:
            return g
        dt = (t1_us - t0_us) / US_PER_S
        jerk = (fc.accel(t1_us) - fc.accel(t0_us)) / dt
        dvar = max(fc.speed_var(t1_us) - fc.speed_var(t0_us), 0.0)
        q = self.jerk_psd if fc.covers(t1_us) else self.jerk_psd_unknown
        return predict(g, dt, q, jerk_in=jerk, speed_var=dvar, accel_bounds=self.accel_bounds)

    def _trim(self) -> None:
        """Keep the entries a late measurement within the history can need: from the last one
        at or before ``newest - history`` on (its posterior is the prior there)."""
        cut = self._times[-1] - self.history_us
        i = bisect.bisect_right(self._times, cut) - 1
        if i > 0:
            del self._entries[:i]
            del self._times[:i]


def _vague(e: _Entry) -> Gaussian:
    """The prior of a track's first measurement: what it measures at its value, with a
    variance far larger than the measurement's (a diffuse prior), the rest at zero mean (an
    acceleration of 0 +- 3 m/s^2: a vehicle's range)."""
    mean = np.zeros(3)
    mean[: len(e.z)] = e.z
    return Gaussian.of(mean, np.diag([1e6, 1e4, 9.0]))


def nees(g: Gaussian, truth) -> float:
    """The normalised estimation error squared of ``g`` against the true state (chi-square
    with 3 degrees of freedom if the filter is consistent)."""
    err = np.asarray(truth, dtype=float) - g.mean
    return float(err @ np.linalg.solve(g.cov, err))


def chi2_interval(dof: int, level: float = 0.95) -> tuple[float, float]:
    """The two-sided ``level`` interval of a chi-square variable with ``dof`` degrees."""
    from scipy.stats import chi2

    a = (1.0 - level) / 2.0
    return float(chi2.ppf(a, dof)), float(chi2.ppf(1.0 - a, dof))

