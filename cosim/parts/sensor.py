"""What a vehicle measures: its own state and, with the onboard range sensor, its predecessor.

A :class:`Sensor` is asked for a :class:`Measurement` at every control tick of its vehicle.
The sensors are a registry, :data:`cosim.parts.SENSORS`, chosen by ``sensor.model``:

* ``none``, :class:`OwnStateSensor`: the vehicle's own position, speed and acceleration, read
  exactly from the plant (design decision 2: own state measured exactly); the predecessor is known
  through packets only.
* ``range`` (the default), :class:`RangeSensor`: the own state plus an automotive radar on the
  vehicle directly ahead (design decisions 2 and 10): the gap ``d = x_{n-1} - x_n - l_v`` and
  the range rate ``v_{n-1} - v_n``, with Gaussian noise (``sensor.gap_noise_std_m``,
  ``sensor.range_rate_noise_std_mps``), a constant bias of the gap (``sensor.gap_bias_m``), a
  maximum range (``sensor.max_range_m``: no target beyond it), an update period
  (``sensor.period_s``), a dropout probability per update (``sensor.dropout_prob``) and a
  measurement latency (``sensor.latency_s``: a reading describes the truth that long before it
  is available). The defaults are a long-range radar's data sheet (docs/model.md, Estimation).
* ``perfect``: the same sensor, exact: every tick reads the true gap and range rate of now, at
  any range, no dropout, no latency (the default before 2026-12-25, with a 200 m range).

Each reading is reported with the time it describes and the predecessor's absolute position
and speed it implies (:attr:`Measurement.reading_t_us`, ``ahead_x_m``, ``ahead_v_mps``: the
reading plus the ego's own exact state at that time), for the estimator's filter; ``gap_m`` is
the last reading dead-reckoned to now with its own range rate (``gap + range_rate * age``, for
controllers that read the gap directly). Out of range, the reading is lost (no target).

A sensor also says which vehicles its vehicle's controller takes as inputs
(:meth:`Sensor.known`): the vehicles it hears, plus the one it measures (with the range
sensor, a follower always knows its immediate predecessor, heard or not).

Noise and dropouts are drawn from the vehicle's keyed ``sensor`` stream
(:func:`cosim.rng.stream`), a fixed three draws per update (one uniform for the dropout, two
standard normals for the noise) whatever the outcome, so that runs differing only in a sensor
setting see the same random numbers (common random numbers). An exact sensor (no noise, no
dropouts) draws nothing: its readings cannot depend on the draws.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..schema import Section, param, schema_section

__all__ = ["Measurement", "Sensor", "OwnStateSensor", "RangeSensor", "NoSensorParams",
           "RangeSensorParams", "PerfectSensorParams"]

_NAN = float("nan")


@dataclass(frozen=True, slots=True)
class Measurement:
    """One tick's measurements of a vehicle.

    Parameters
    ----------
    x_m, v_mps, a_mps2 : float
        The vehicle's own rear-bumper position (m), speed (m/s) and acceleration (m/s^2).
    gap_m : float
        The range sensor's gap to the immediate predecessor now (m): the last reading
        dead-reckoned to now; NaN without a reading (sensor off, no predecessor, out of range).
    range_rate_mps : float
        The predecessor's speed minus the own speed, as last read (m/s); NaN without.
    reading_age_s : float
        Age of the last reading (s): its latency at an update, more between updates and after
        dropouts.
    reading_t_us : int
        The time the last reading describes (-1 without a reading).
    ahead_x_m, ahead_v_mps : float
        The predecessor's rear-bumper position and speed the last reading implies at
        ``reading_t_us`` (the reading plus the ego's exact state then); NaN without.
    """

    x_m: float
    v_mps: float
    a_mps2: float
    gap_m: float = _NAN
    range_rate_mps: float = _NAN
    reading_age_s: float = _NAN
    reading_t_us: int = -1
    ahead_x_m: float = _NAN
    ahead_v_mps: float = _NAN

    @property
    def has_range(self) -> bool:
        """True when the range sensor has a reading of the predecessor."""
        return math.isfinite(self.gap_m)


class Sensor(Protocol):
    """A vehicle's sensors, read once per control tick."""

    def measure(self, now_us: int) -> Measurement:
        """The measurement at ``now_us`` (integer microseconds)."""
        ...

    def known(self, heard: tuple[int, ...]) -> tuple[int, ...]:
        """The vehicles the controller takes as inputs: ``heard`` (the in-neighbours, in
        order) plus any vehicle this sensor measures."""
        ...


class OwnStateSensor:
    """The vehicle's own state, read exactly from the plant's true state.

    Parameters
    ----------
    plant : cosim.vehicle.Plant
        The plant (the truth); its state is read, never written.
    vehicle : int
        The vehicle's id (its row).
    """

    __slots__ = ("_plant", "_i")

    def __init__(self, plant, vehicle: int):
        self._plant = plant
        self._i = int(vehicle)

    def measure(self, now_us: int) -> Measurement:
        x, v, a = self._plant.state[self._i].tolist()
        return Measurement(x, v, a)

    def known(self, heard: tuple[int, ...]) -> tuple[int, ...]:
        """Only the vehicles heard: the predecessor is known through packets only."""
        return heard


class RangeSensor:
    """The own state plus a range sensor on the vehicle directly ahead (see the module
    docstring).

    Parameters
    ----------
    plant : cosim.vehicle.Plant
        The truth.
    vehicle : int
        The ego's id (>= 1; vehicle 0 has no predecessor and gets no reading).
    config : RangeSensorParams or PerfectSensorParams
        The sensor's settings.
    stream : numpy.random.Generator
        The vehicle's keyed ``sensor`` stream.
    """

    __slots__ = ("_plant", "_i", "_cfg", "_rng", "_period_us", "_latency_us", "_next_us",
                 "_reading", "_length_m", "_exact", "_truth")

    def __init__(self, plant, vehicle: int, config, stream: np.random.Generator):
        self._plant = plant
        self._i = int(vehicle)
        self._cfg = config
        self._rng = stream
        self._period_us = int(round(config.period_s * 1_000_000))
        self._latency_us = int(round(config.latency_s * 1_000_000))
        self._next_us = 0
        # the last reading: (t_us, gap_m, rate_mps, ego x_m then, ego v_mps then)
        self._reading: tuple[int, float, float, float, float] | None = None
        self._length_m = float(plant.params.length_m)
        self._exact = (config.gap_noise_std_m == 0.0 and config.range_rate_noise_std_mps == 0.0
                       and config.dropout_prob == 0.0)
        # the truth of the ticks a reading still to come describes: (t_us, x, v, x_ahead,
        # v_ahead), oldest first (only with a latency)
        self._truth: deque[tuple[int, float, float, float, float]] = deque()

    def _update(self, t_us: int, x: float, v: float, gap_m: float, rate_mps: float) -> None:
        """A new reading at ``t_us`` of the true gap ``gap_m`` and range rate ``rate_mps``, the
        ego at ``x``, ``v`` then (its three draws taken whatever the outcome)."""
        cfg = self._cfg
        if self._exact:
            u_drop, n_gap, n_rate = 1.0, 0.0, 0.0
        else:
            u_drop = float(self._rng.random())
            n_gap, n_rate = self._rng.standard_normal(2).tolist()
        if gap_m > cfg.max_range_m:
            self._reading = None
        elif u_drop >= cfg.dropout_prob:
            self._reading = (t_us, gap_m + cfg.gap_bias_m + cfg.gap_noise_std_m * n_gap,
                             rate_mps + cfg.range_rate_noise_std_mps * n_rate, x, v)

    def measure(self, now_us: int) -> Measurement:
        st, i = self._plant.state, self._i
        x, v, a = st[i].tolist()
        if i == 0:
            return Measurement(x, v, a)
        x_ahead, v_ahead, _ = st[i - 1].tolist()
        truth = self._truth
        truth.append((now_us, x, v, x_ahead, v_ahead))
        # the readings whose latency has passed, in time order (at most one per tick)
        while truth and truth[0][0] + self._latency_us <= now_us:
            t_us, xe, ve, xa, va = truth.popleft()
            if t_us >= self._next_us:
                self._update(t_us, xe, ve, xa - xe - self._length_m, va - ve)
                self._next_us = t_us + self._period_us
        r = self._reading
        if r is None:
            return Measurement(x, v, a)
        t_us, gap, rate, xe, ve = r
        age_s = (now_us - t_us) / 1_000_000
        return Measurement(x, v, a, gap + rate * age_s, rate, age_s, t_us,
                           xe + self._length_m + gap, ve + rate)

    def known(self, heard: tuple[int, ...]) -> tuple[int, ...]:
        """The vehicles heard plus the immediate predecessor (heard or not), sorted; only those
        heard for the leader."""
        return tuple(sorted(set(heard) | {self._i - 1})) if self._i > 0 else heard


# --------------------------------------------------------------------------------------------
# The parameters (of the registry's entries, :data:`cosim.parts.SENSORS`)
# --------------------------------------------------------------------------------------------


@schema_section("sensor.")
class NoSensorParams(Section):
    """No onboard sensor on the predecessor (no parameters)."""

    def certainly_draws(self) -> bool:
        """Never: the own state is measured exactly."""
        return False


@schema_section("sensor.")
class RangeSensorParams(Section):
    """The range sensor's settings. Defaults: the Continental ARS 408-21 long-range radar's
    data sheet (near range, up to 70 m), its accuracy figures taken as one standard deviation;
    the dropout rate is an assumption (the data sheet gives none). See docs/model.md
    (Estimation)."""

    gap_noise_std_m: float = param(0.1, "standard deviation of the gap measurement's "
                                   "Gaussian noise", unit="m", ge=0.0, le=10.0)
    range_rate_noise_std_mps: float = param(0.12, "standard deviation of the range rate's "
                                            "Gaussian noise", unit="m/s", ge=0.0, le=10.0)
    gap_bias_m: float = param(0.0, "constant error added to every gap reading (the estimator "
                              "does not know it)", unit="m", ge=-10.0, le=10.0)
    max_range_m: float = param(250.0, "no reading when the true gap is longer than this",
                               unit="m", gt=0.0, le=1000.0)
    period_s: float = param(0.1, "update period of the readings (a multiple of the control "
                            "period); between updates the last reading is dead-reckoned "
                            "with its range rate", unit="s", gt=0.0, le=10.0)
    dropout_prob: float = param(0.05, "probability that an update is lost (the previous "
                                "reading is then dead-reckoned further)", ge=0.0, le=1.0)
    latency_s: float = param(0.1, "measurement latency: a reading describes the truth this "
                             "long before it is available (a multiple of the control period)",
                             unit="s", ge=0.0, le=10.0)

    def certainly_draws(self) -> bool:
        """Whether the sensor is sure to draw random numbers: with noise or dropouts (the
        study runner asks, :func:`cosim.study.runner.certainly_draws`)."""
        return (self.gap_noise_std_m > 0.0 or self.range_rate_noise_std_mps > 0.0
                or self.dropout_prob > 0.0)


@schema_section("sensor.")
class PerfectSensorParams(Section):
    """The exact range sensor (no parameters): every tick reads the true gap and range rate of
    now, at any range."""

    gap_noise_std_m = 0.0
    range_rate_noise_std_mps = 0.0
    gap_bias_m = 0.0
    max_range_m = math.inf
    period_s = 0.0
    dropout_prob = 0.0
    latency_s = 0.0

    def certainly_draws(self) -> bool:
        """Never: the readings are exact."""
        return False
