"""A vehicle is four parts: Sensor, Estimator, Controller and Sender (and a run has a Recorder).

::

              truth (plant)                      packets from in-neighbours
                   |                                        |
                Sensor  -- own state ------------>  Estimator (packet table + predictor)
                   |                                        |   beliefs (plan | GP | hold)
                   +-------------> Controller <-------------+
                                      |  u, plan
                Sender (beacon: state, samples, GP fit, plan) --> links (loss, latency)

The assembly (:mod:`cosim.assembly`) builds the parts; the engine (:mod:`cosim.engine`) only
owns the clock: it starts one process per role (the plant, the control ticks, each vehicle's
beacons), schedules a delivery per packet and hands what happens to the parts and the
:class:`Recorder`. Each part is a small class with a
Protocol or a single implementation here; the controller declares the belief mode it wants.
The sensors are a registry, :data:`SENSORS` (``sensor.model``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..control.base import Controller
from ..registry import Entry, Registry
from .estimator import Estimator
from .recorder import PACKET_DTYPE, Recorder, RunTrace
from .sender import GPFits, Sender
from .sensor import (
    Measurement,
    NoSensorParams,
    OwnStateSensor,
    PerfectSensorParams,
    RangeSensor,
    RangeSensorParams,
    Sensor,
)

__all__ = ["Vehicle", "Sensor", "Measurement", "OwnStateSensor", "RangeSensor", "SENSORS",
           "make_sensor", "Estimator", "Sender", "GPFits", "Recorder", "RunTrace",
           "PACKET_DTYPE"]


def _own_state(p: NoSensorParams, plant, vehicle: int,
               stream: np.random.Generator) -> OwnStateSensor:
    return OwnStateSensor(plant, vehicle)


def _range(p: RangeSensorParams, plant, vehicle: int,
           stream: np.random.Generator) -> RangeSensor:
    return RangeSensor(plant, vehicle, p, stream)


SENSORS: Registry[Any, Callable[..., Sensor]] = Registry("sensor", (
    Entry("none", NoSensorParams, _own_state,
          "own state only; the predecessor known through packets only, the "
          "communication-only reading"),
    Entry("range", RangeSensorParams, _range,
          "own state plus a radar on the immediate predecessor: its gap and range rate, "
          "noisy, delayed, with dropouts (defaults: a long-range radar's data sheet)"),
    Entry("perfect", PerfectSensorParams, _range,
          "own state plus an exact range sensor on the immediate predecessor: the true gap "
          "and range rate of now at every tick"),
))
"""Sensors by ``sensor.model``: ``entry.factory(entry.params, plant, vehicle, stream) ->
Sensor`` (``plant``: the truth it reads, never writes; ``stream``: the vehicle's keyed
``sensor`` stream, the owner of every measurement-noise draw)."""


def make_sensor(scenario, plant, vehicle: int, stream: np.random.Generator) -> Sensor:
    """The sensor of ``vehicle`` that ``sensor.model`` selects (:data:`SENSORS`).

    Parameters
    ----------
    scenario : cosim.config.Scenario
        The scenario.
    plant : cosim.vehicle.Plant
        The truth the sensor reads.
    vehicle : int
        The vehicle's id.
    stream : numpy.random.Generator
        The vehicle's keyed ``sensor`` stream (the owner of every measurement-noise draw;
        the exact own-state sensor draws nothing from it).
    """
    cfg = scenario.sensor
    return SENSORS[cfg.model].factory(cfg.model_params, plant, vehicle, stream)


@dataclass(frozen=True, slots=True)
class Vehicle:
    """One vehicle's parts.

    Parameters
    ----------
    vehicle : int
        Its id (0 = leader).
    sensor : Sensor
        What it measures.
    estimator : Estimator
        What it believes about the vehicles it hears.
    controller : Controller
        What it decides.
    sender : Sender
        What it broadcasts.
    """

    vehicle: int
    sensor: Sensor
    estimator: Estimator
    controller: Controller
    sender: Sender
