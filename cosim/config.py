"""Scenario configuration: a frozen, typed, unit-suffixed schema with strict validation.

Every parameter lives in a frozen keyword-only dataclass section. Each field carries its unit,
its allowed range (or choices) and a one-line meaning in the field metadata; validation, the
TOML reference printed by ``cosim config`` and the docs are all generated from that schema, so
they cannot drift apart. The machinery (fields, sections, checks, the generated references)
is :mod:`cosim.schema`; this module assembles the :class:`Scenario` from its sections and from
the registries (:mod:`cosim.registry`) of the plug-ins:

* ``[channel]``: ``model`` chooses a loss model of :data:`cosim.network.channel.LOSS_MODELS`,
  ``latency_model`` a latency model of :data:`~cosim.network.channel.LATENCY_MODELS`; every
  model's parameters (its own frozen section) sit side by side as flat keys;
* ``[controller]``: ``name`` chooses a follower controller of
  :data:`cosim.control.FOLLOWER_CONTROLLERS`; each one has its own sub-section
  (``controller.linear``, ``controller.smpc``);
* ``[leader]``: ``profile`` chooses a reference profile of :data:`cosim.leader.LEADER_PROFILES`
  (its parameters side by side as flat keys);
* ``[sensor]``: ``model`` chooses a sensor of :data:`cosim.parts.SENSORS` (likewise);
* ``[topology]``: ``r`` is the look-ahead depth of the topologies whose builder
  (:data:`cosim.topology.BUILDERS`) takes an ``r``; any other topology requires the default.

Loading never executes anything: TOML is parsed with :mod:`tomllib`, values are checked
against the schema, unknown keys are errors that name the key and what is allowed; a key that
was replaced (:data:`REPLACED_KEYS`) is an error naming its replacement.
"""

from __future__ import annotations

import functools
import hashlib
import json
import tomllib
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

from . import schema
from .control import FOLLOWER_CONTROLLERS
from .control.params import LinearConfig, SMPCConfig
from .leader import LEADER_PROFILES
from .network.channel import LATENCY_MODELS, LOSS_MODELS
from .parts import SENSORS
from .paths import resolve_file_keys
from .schema import ConfigError, KeyNames, PrefixNames, param, section
from .schema import Section as _Section
from .topology import BUILDERS, TOPOLOGY_R, TopologyFile, check_topology_r, read_topology

__all__ = [
    "ConfigError",
    "Scenario",
    "PlatoonConfig",
    "TimingConfig",
    "LeaderConfig",
    "ChannelConfig",
    "TopologyConfig",
    "ControllerConfig",
    "LinearConfig",
    "SMPCConfig",
    "LeaderMPCConfig",
    "GPConfig",
    "PredictionConfig",
    "SensorConfig",
    "EstimationConfig",
    "CollisionConfig",
    "OutputConfig",
    "REPLACED_KEYS",
    "parse_override",
    "schema_rows",
]

REPLACED_KEYS = MappingProxyType({
    "sensor.enabled": 'sensor.model = "range" (was true) or "none" (was false)',
})
"""Keys that are no longer part of the schema -> what replaces them (for the error message)."""


def _reject_replaced(dotted: str) -> None:
    if dotted in REPLACED_KEYS:
        raise ConfigError(f"{dotted} is no longer a key; use {REPLACED_KEYS[dotted]}", dotted)


_MISSING = object()


def _kw(cls: type, prefix: str) -> type:
    return schema.schema_section(prefix)(cls)


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------


class PlatoonConfig(_Section):
    """The vehicles (paper Table I)."""

    n_vehicles: int = param(10, "vehicles in the platoon, leader included (leader id 0)",
                            ge=2, le=200)
    length_m: float = param(5.0, "vehicle length l_v", unit="m", gt=0.0, le=50.0)
    standstill_m: float = param(2.0, "standstill distance d_s of the spacing policy", unit="m",
                                ge=0.0, le=50.0)
    headway_s: float = param(0.6, "time headway tau of the spacing policy d* = tau v + d_s",
                             unit="s", ge=0.0, le=5.0)
    eb_threshold_m: float = param(0.5, "emergency braking when gap error + this <= 0 (d_under)",
                                  unit="m", ge=0.0, le=50.0)
    driveline_bandwidth_per_s: float = param(10.0, "driveline bandwidth f: a' = f (u - a)",
                                             unit="1/s", gt=0.0, le=1000.0)
    accel_min_mps2: float = param(-4.0, "acceleration lower bound a_min", unit="m/s^2",
                                  ge=-20.0, lt=0.0)
    accel_max_mps2: float = param(3.0, "acceleration upper bound a_max", unit="m/s^2",
                                  gt=0.0, le=20.0)
    input_min_mps2: float = param(-4.0, "input lower bound u_min (also the EB input)",
                                  unit="m/s^2", ge=-20.0, lt=0.0)
    input_max_mps2: float = param(3.0, "input upper bound u_max", unit="m/s^2", gt=0.0,
                                  le=20.0)
    speed_max_mps: float = param(35.0, "speed limit v_max (decision: the paper gives none)",
                                 unit="m/s", gt=0.0, le=100.0)


PlatoonConfig = _kw(PlatoonConfig, "platoon.")


class TimingConfig(_Section):
    """Clocks: control period, beacon period and plant integration step."""

    control_period_s: float = param(0.1, "control period t_s (every vehicle ticks at k t_s)",
                                    unit="s", ge=0.001, le=1.0)
    beacon_period_s: float = param(0.1, "beacon period t_c (10 Hz)", unit="s", ge=0.001,
                                   le=10.0)
    beacon_offset_s: float = param(0.0, "beacons leave this long after the sender's tick "
                                   "(0 = right after it, same instant)", unit="s", ge=0.0,
                                   le=10.0)
    beacon_phase: str = param("aligned", "aligned: every vehicle beacons at the same instants; "
                              "random: each vehicle gets a fixed random phase in [0, t_c) "
                              "(keyed stream, quantised to the plant step)",
                              choices=("aligned", "random"))
    beacon_jitter_s: float = param(0.0, "each beacon is delayed by a uniform random jitter "
                                   "in [0, this] (keyed stream, quantised to the plant step)",
                                   unit="s", ge=0.0, le=1.0)
    plant_step_s: float = param(0.01, "exact-integration sub-step of the plant; must divide "
                                "the control period", unit="s", ge=1e-4, le=1.0)

    def _check(self, names: KeyNames) -> None:
        for key in ("control_period_s", "beacon_period_s", "beacon_offset_s"):
            ratio = getattr(self, key) / self.plant_step_s
            if abs(ratio - round(ratio)) > 1e-9:
                raise ConfigError(f"timing.{key} = {getattr(self, key)} must be a multiple of "
                                  f"timing.plant_step_s = {self.plant_step_s}", f"timing.{key}")


TimingConfig = _kw(TimingConfig, "timing.")


class LeaderMPCConfig(_Section):
    """The leader's MPC: cost sum_k speed_weight (v - v*)^2 + accel_weight a^2 (Q_0)."""

    speed_weight: float = param(5.0, "weight of (v(k) - v*(t + k t_s))^2", ge=0.0, le=1e6)
    accel_weight: float = param(1.0, "weight of a(k)^2", ge=0.0, le=1e6)


LeaderMPCConfig = _kw(LeaderMPCConfig, "leader.mpc.")


def _leader_check(self: Any, names: KeyNames) -> None:
    LEADER_PROFILES.check_flat(self, self.profile, names,
                               f'{names.label("profile")} = "{self.profile}"')


def _profile_params(self: Any) -> Any:
    """The parameters of the selected profile (e.g. a ``TableProfileParams``)."""
    return LEADER_PROFILES.params_of(self.profile, self, PrefixNames(self._prefix))


LeaderConfig = schema.make_section(
    "LeaderConfig", "leader.",
    """The leader's reference speed profile v0*(t).

    Generated from the registry :data:`cosim.leader.LEADER_PROFILES`: ``profile`` chooses the
    profile and every profile's parameters are flat keys of this section (``table_time_s``,
    ..., ``trace_csv``); ``profile_params`` is the selected profile's parameter section.
    """,
    [("profile", str, LEADER_PROFILES.selector("paper", "reference")),
     *LEADER_PROFILES.flat_fields(),
     ("input_min_mps2", float, param(-3.8, "the leader's input lower bound u_min (its "
                                     "braking limit); 0 = platoon.input_min_mps2 (its "
                                     "acceleration bound stays platoon.accel_min_mps2)",
                                     unit="m/s^2", ge=-20.0, le=0.0)),
     ("mpc", LeaderMPCConfig, section(LeaderMPCConfig, "the leader's MPC weights"))],
    module=__name__,
    namespace={"_check": _leader_check, "profile_params": property(_profile_params)})


def _channel_check(self: Any, names: KeyNames) -> None:
    LOSS_MODELS.check_flat(self, self.model, names, f'{names.label("model")} = "{self.model}"')
    LATENCY_MODELS.check_flat(self, self.latency_model, names,
                              f'{names.label("latency_model")} = "{self.latency_model}"')


def _loss_params(self: Any) -> Any:
    """The parameters of the selected loss model (e.g. a ``GilbertElliottParams``)."""
    return LOSS_MODELS.params_of(self.model, self, PrefixNames(self._prefix))


def _latency_params(self: Any) -> Any:
    """The parameters of the selected latency model (e.g. a ``UniformLatencyParams``)."""
    return LATENCY_MODELS.params_of(self.latency_model, self, PrefixNames(self._prefix))


ChannelConfig = schema.make_section(
    "ChannelConfig", "channel.",
    """The wireless links (every directed link of the topology has its own loss stream).

    Generated from the registries :data:`~cosim.network.channel.LOSS_MODELS` and
    :data:`~cosim.network.channel.LATENCY_MODELS`: ``model`` and ``latency_model`` choose
    the models, and every model's parameters are flat keys of this section (``per``,
    ``p_gb``, ..., ``latency_s``, ...); ``loss_params`` / ``latency_params`` are the selected
    models' parameter sections. Every key can also be set per link as an attribute of a
    topology edge (``[[edge]]`` tables), e.g. ``model = "gilbert_elliott"`` and ``p_gb =
    0.05``; see :mod:`cosim.network.channel`.
    """,
    [("model", str, LOSS_MODELS.selector("bernoulli", "loss model of every link")),
     *LOSS_MODELS.flat_fields(),
     ("latency_model", str, LATENCY_MODELS.selector(
         "constant", "latency of every delivered packet")),
     *LATENCY_MODELS.flat_fields()],
    module=__name__,
    namespace={"_check": _channel_check, "loss_params": property(_loss_params),
               "latency_params": property(_latency_params)})


class TopologyConfig(_Section):
    """The information-flow topology: who hears whom."""

    name: str = param("r_look_ahead", "catalogue name (see topologies/) or a path to a "
                      "topology file")
    r: int = param(1, "look-ahead depth r, for the topologies whose builder takes an r ("
                   + ", ".join(n for n, e in BUILDERS.items() if TOPOLOGY_R in e.param_names())
                   + ") and whose file does not set it; any other topology requires the "
                   "default 1", ge=1, le=199)
    allow_isolated: bool = param(False, "allow followers that hear nobody")

    @functools.cached_property
    def file(self) -> TopologyFile:
        """The topology's file, resolved and read once for this configuration
        (:func:`cosim.topology.read_topology`; a :class:`ConfigError` when there is none)."""
        return read_topology(self.name)


TopologyConfig = _kw(TopologyConfig, "topology.")




ControllerConfig = schema.make_section(
    "ControllerConfig", "controller.",
    """The followers' controller (the leader always runs its own MPC).

    Generated from the registry :data:`cosim.control.FOLLOWER_CONTROLLERS`: ``name`` chooses
    the controller and every controller has its own sub-section (``controller.<name>``).
    """,
    [("name", str, FOLLOWER_CONTROLLERS.selector("smpc", "follower controller")),
     ("horizon_steps", int, param(7, "MPC horizon N (also the length of the shared plan)",
                                  ge=1, le=50)),
     *FOLLOWER_CONTROLLERS.section_fields()],
    module=__name__)


class GPConfig(_Section):
    """The Gaussian-process speed model each sender fits and broadcasts (paper Sec. II)."""

    enabled: bool = param(True, "fit and broadcast a GP at every beacon")
    samples: int = param(5, "speed samples in the GP window (100 ms apart)", ge=2, le=50)
    mean: str = param("centred", "GP mean: zero on centred data (decision, design decision 9's "
                      "rule), literal zero, or a linear trend", choices=("centred", "zero",
                                                                           "linear"))
    learn_signal: bool = param(False, "also learn the signal std s (paper: s = 1)")
    signal_mps: float = param(1.0, "signal std s of the RBF kernel", unit="m/s", gt=0.0,
                              le=100.0)
    gamma_init_s: float = param(1.0, "length scale gamma of the first fit's start", unit="s",
                                gt=0.0, le=100.0)
    noise_init_mps: float = param(0.1, "noise std gamma_noise of the first fit's start",
                                  unit="m/s", gt=0.0, le=10.0)
    gamma_bounds_s: tuple[float, ...] = param([0.05, 20.0], "bounds of the length scale",
                                              unit="s", gt=0.0, le=1000.0)
    noise_bounds_mps: tuple[float, ...] = param([1e-3, 2.0], "bounds of the noise std",
                                                unit="m/s", gt=0.0, le=100.0)
    max_iter: int = param(50, "conjugate-gradient iterations per fit", ge=1, le=1000)
    gtol: float = param(1e-5, "the fit stops when the LOO objective's projected gradient with "
                        "respect to the log-parameters is at most this (infinity norm); a "
                        "start already within it is kept without any CG iteration",
                        unit="nats", gt=0.0, le=1.0)
    seed_grid: bool = param(True, "also start the CG from the best point of a coarse grid "
                            "when it beats the warm start (the LOO objective of 5 samples is "
                            "often bimodal); false = the paper's plain warm-started CG")

    def _check(self, names: KeyNames) -> None:
        for key in ("gamma_bounds_s", "noise_bounds_mps"):
            b = getattr(self, key)
            if len(b) != 2 or not b[0] < b[1]:
                raise ConfigError(f"gp.{key} must be [low, high] with low < high, got "
                                  f"{list(b)}", f"gp.{key}")
        if not self.gamma_bounds_s[0] <= self.gamma_init_s <= self.gamma_bounds_s[1]:
            raise ConfigError("gp.gamma_init_s must lie inside gp.gamma_bounds_s",
                              "gp.gamma_init_s")
        if not self.noise_bounds_mps[0] <= self.noise_init_mps <= self.noise_bounds_mps[1]:
            raise ConfigError("gp.noise_init_mps must lie inside gp.noise_bounds_mps",
                              "gp.noise_init_mps")


GPConfig = _kw(GPConfig, "gp.")


class PredictionConfig(_Section):
    """How a receiver turns the latest packets into beliefs."""

    fresh_age_s: float = param(-1.0, "a packet is fresh while its age <= this; -1 = beacon "
                               "period + channel latency", unit="s", ge=-1.0, le=60.0)
    clip_speed_at_zero: bool = param(True, "clip forecast speeds (GP mean, GP-extended "
                                     "plans) at 0 m/s: a vehicle does not reverse; false "
                                     "= the first reading's forecasts, which could go negative")

    def _check(self, names: KeyNames) -> None:
        if self.fresh_age_s != -1.0 and self.fresh_age_s < 0.0:
            raise ConfigError("prediction.fresh_age_s must be >= 0 (or -1 for automatic)",
                              "prediction.fresh_age_s")


PredictionConfig = _kw(PredictionConfig, "prediction.")


class EstimationConfig(_Section):
    """How a follower estimates the vehicles it knows (design decision 10; docs/model.md,
    Estimation): a Kalman filter fusing range readings and packets, and the margins the
    controller takes from its uncertainty."""

    model: str = param("kalman", "kalman = a jerk-driven Kalman filter per known vehicle "
                       "fuses readings and packets, beliefs planned against the lower "
                       "confidence bound of positions; raw = the readings taken as the truth "
                       "and every packet believed whatever its age (before 2026-12-25)",
                       choices=("kalman", "raw"))
    jerk_psd_m2ps5: float = param(1.0, "power spectral density of the unknown jerk while "
                                  "a packet's shared plan covers the interval (the filter's "
                                  "process noise beside the forecast's own)",
                                  unit="m^2/s^5", gt=0.0, le=1e4)
    jerk_psd_unknown_m2ps5: float = param(20.0, "the same beyond the newest packet's plan or "
                                          "without any packet (a vehicle whose manoeuvres are "
                                          "not known: its acceleration's std grows by 3 m/s^2 "
                                          "in 0.45 s)", unit="m^2/s^5", gt=0.0, le=1e4)
    packet_position_std_m: float = param(0.01, "noise of a packet's position (the sender "
                                         "knows its state exactly; this keeps the update "
                                         "well posed)", unit="m", gt=0.0, le=10.0)
    packet_speed_std_mps: float = param(0.01, "noise of a packet's speed", unit="m/s",
                                        gt=0.0, le=10.0)
    packet_accel_std_mps2: float = param(0.05, "noise of a packet's acceleration",
                                         unit="m/s^2", gt=0.0, le=10.0)
    margin_sigma: float = param(-1.0, "z: believed positions move back by z standard "
                                "deviations; -1 = the standard normal quantile of 1 - "
                                "controller.smpc.chance_level_per_step", ge=-1.0, le=10.0)
    max_packet_age_s: float = param(2.0, "a packet older than this makes no belief (no "
                                    "ghosts), except the immediate predecessor's",
                                    unit="s", gt=0.0, le=3600.0)
    history_s: float = param(2.0, "how far back a late packet is fused at its own time",
                             unit="s", gt=0.0, le=60.0)

    def _check(self, names: KeyNames) -> None:
        if self.margin_sigma != -1.0 and self.margin_sigma < 0.0:
            raise ConfigError("estimation.margin_sigma must be >= 0 (or -1 for automatic)",
                              "estimation.margin_sigma")


EstimationConfig = _kw(EstimationConfig, "estimation.")


def _sensor_check(self: Any, names: KeyNames) -> None:
    SENSORS.check_flat(self, self.model, names, f'{names.label("model")} = "{self.model}"')


def _sensor_params(self: Any) -> Any:
    """The parameters of the selected sensor (e.g. a ``RangeSensorParams``)."""
    return SENSORS.params_of(self.model, self, PrefixNames(self._prefix))


SensorConfig = schema.make_section(
    "SensorConfig", "sensor.",
    """The onboard sensor on the immediate predecessor (design decision 2).

    Generated from the registry :data:`cosim.parts.SENSORS`: ``model`` chooses the
    sensor (``range``: a radar measuring the gap to the vehicle directly ahead and its range
    rate; the predecessor's predicted trajectory, shared plan or GP forecast, is re-anchored at
    the measurement) and every sensor's parameters are flat keys of this section;
    ``model_params`` is the selected sensor's parameter section.
    """,
    [("model", str, SENSORS.selector("range", "sensor on the immediate predecessor")),
     *SENSORS.flat_fields()],
    module=__name__,
    namespace={"_check": _sensor_check, "model_params": property(_sensor_params)})


class CollisionConfig(_Section):
    """What a collision (true gap <= 0) does, and how the safety metrics treat it.

    By default a collision is physical (``stop``: the pair comes to rest in contact) and EB is
    counted only before a vehicle's first collision (design decision 9); ``ghost`` with
    ``eb_after_collision = true`` reproduces the outputs recorded before collisions were
    physical (``studies/presets/first_reading.toml``). See ``docs/model.md`` (Collisions).
    """

    action: str = param("stop", "at contact (true gap reaches 0 in a plant sub-step): stop = "
                        "both vehicles come to rest in contact and stay stopped (their inputs "
                        "ignored), end = the run ends at the first collision, ghost = counted "
                        "only, the vehicles drive through each other (legacy)",
                        choices=("stop", "end", "ghost"))
    eb_after_collision: bool = param(False, "eb_duration_s and eb_onsets also count the ticks at "
                                     "and after the vehicle's first collision (legacy); false = "
                                     "only the ticks before it")
    ttc_threshold_s: float = param(1.5, "time-to-collision threshold of the exposure metric "
                                   "ttc_exposure_s (TET: time with TTC <= this)", unit="s",
                                   gt=0.0, le=60.0)


CollisionConfig = _kw(CollisionConfig, "collision.")


class OutputConfig(_Section):
    """What a run records."""

    timeseries: bool = param(True, "record timeseries.csv (every control tick)")
    packets: bool = param(True, "record packets.csv (every packet on every link)")
    predictions: bool = param(False, "record predictions.csv (forecast vs truth per step)")
    format: str = param("csv", "table files: csv, or parquet (needs pyarrow: pip install "
                        "'cosim[parquet]'); manifest.json stays JSON", choices=("csv", "parquet"))
    safety_metrics: bool = param(True, "also write the safety metrics to metrics.csv "
                                 "(first_collision_s, impact_speed_mps, min_ttc_s, "
                                 "ttc_exposure_s, max_drac_mps2, ended_at_s; appended after "
                                 "the others); false = the legacy metric set")


OutputConfig = _kw(OutputConfig, "output.")


class Scenario(_Section):
    """One simulated scenario. Defaults: the paper's Fig. 4 experiment.

    Build from keywords (``Scenario(duration_s=30)``), from a nested dict
    (:meth:`from_dict`), from TOML (:meth:`from_toml`), and derive variants with dotted
    overrides (:meth:`with_overrides`). Instances are frozen and validated.
    """

    duration_s: float = param(60.0, "simulated time", unit="s", gt=0.0, le=86400.0)
    seed: int = param(0, "root seed of every random stream", ge=0, le=2**63 - 1)
    trial: int = param(0, "trial index (streams are keyed by trial, sender, receiver)", ge=0,
                       le=2**31 - 1)
    platoon: PlatoonConfig = section(PlatoonConfig, "the vehicles")
    timing: TimingConfig = section(TimingConfig, "clocks")
    leader: LeaderConfig = section(LeaderConfig, "the leader's reference profile")
    channel: ChannelConfig = section(ChannelConfig, "the wireless links")
    topology: TopologyConfig = section(TopologyConfig, "the information-flow topology")
    controller: ControllerConfig = section(ControllerConfig, "the followers' controller")
    gp: GPConfig = section(GPConfig, "the broadcast Gaussian-process model")
    prediction: PredictionConfig = section(PredictionConfig, "beliefs from packets")
    sensor: SensorConfig = section(SensorConfig, "the onboard sensor on the predecessor")
    estimation: EstimationConfig = section(EstimationConfig, "what a follower knows, and "
                                           "how well")
    collision: CollisionConfig = section(CollisionConfig, "what a collision does")
    output: OutputConfig = section(OutputConfig, "recorded outputs")

    def _check(self, names: KeyNames) -> None:
        check_topology_r(self.topology, self.platoon.n_vehicles, at_config=True)
        ratio = self.sensor.period_s / self.timing.control_period_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(f"sensor.period_s = {self.sensor.period_s} s must be a multiple "
                              f"of timing.control_period_s = {self.timing.control_period_s} s "
                              "(the sensor is read at the control ticks)", "sensor.period_s")
        ratio = self.sensor.latency_s / self.timing.control_period_s
        if abs(ratio - round(ratio)) > 1e-9:
            raise ConfigError(f"sensor.latency_s = {self.sensor.latency_s} s must be a multiple "
                              f"of timing.control_period_s = {self.timing.control_period_s} s "
                              "(the sensor is read at the control ticks)", "sensor.latency_s")
        margin = self.controller.smpc.eb_predict_margin_m
        if margin >= self.platoon.eb_threshold_m:
            raise ConfigError(f"controller.smpc.eb_predict_margin_m = {margin} m must be below "
                              f"platoon.eb_threshold_m = {self.platoon.eb_threshold_m} m (the "
                              "predicted EB mode starts that much before the threshold)",
                              "controller.smpc.eb_predict_margin_m")

    # -- construction ------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Scenario:
        """Build (and validate) from a nested mapping; unknown keys are errors, a replaced key
        (:data:`REPLACED_KEYS`) an error naming its replacement."""
        if isinstance(data, Mapping):
            for dotted in REPLACED_KEYS:
                node: Any = data
                for part in dotted.split("."):
                    node = node.get(part, _MISSING) if isinstance(node, Mapping) else _MISSING
                if node is not _MISSING:
                    _reject_replaced(dotted)
        return super().from_dict(data)

    @classmethod
    def from_toml(cls, path: str | Path) -> Scenario:
        """Read a scenario file (TOML). Relative paths inside it resolve against its folder."""
        path = Path(path)
        try:
            with path.open("rb") as fh:
                data = tomllib.load(fh)
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such scenario file", str(path)) from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}", str(path)) from None
        data = resolve_file_keys(data, path.parent)
        return cls.from_dict(data)

    def with_overrides(self, overrides: Mapping[str, Any]) -> Scenario:
        """A copy with dotted keys replaced, e.g. ``{"channel.per": 0.5}``."""
        data = self.to_dict()
        for dotted, value in overrides.items():
            _reject_replaced(dotted)
            parts = dotted.split(".")
            node: Any = data
            for i, part in enumerate(parts[:-1]):
                if not isinstance(node, dict) or not isinstance(node.get(part), dict):
                    raise ConfigError(f"unknown key '{dotted}' ('{'.'.join(parts[:i + 1])}' "
                                      "is not a section)", dotted)
                node = node[part]
            if parts[-1] not in node:
                prefix = ".".join(parts[:-1])
                allowed = ", ".join(k for k in node)
                raise ConfigError(f"unknown key '{dotted}'; allowed keys in "
                                  f"{prefix or 'the top level'}: {allowed}", dotted)
            if isinstance(node[parts[-1]], dict):
                raise ConfigError(f"{dotted} is a section; set one of its keys", dotted)
            node[parts[-1]] = value
        return type(self).from_dict(data)

    # -- identity ----------------------------------------------------------------------------

    def to_json(self) -> str:
        """Canonical JSON (sorted keys), the input of :meth:`config_hash`."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def config_hash(self) -> str:
        """SHA-256 of the canonical JSON: identifies the resolved configuration."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()

    def to_toml(self, comments: bool = True) -> str:
        """The scenario as TOML; with ``comments`` every key carries its meaning, unit, range."""
        return _to_toml(self, comments)


Scenario = _kw(Scenario, "")


# --------------------------------------------------------------------------------------------
# Overrides and the generated reference
# --------------------------------------------------------------------------------------------


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``KEY=VALUE`` from the command line. VALUE is read as a TOML value when it is
    one (numbers, true/false, quoted strings, [lists]); otherwise it is taken as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE", text)
    key, raw = text.split("=", 1)
    key = key.strip()
    raw = raw.strip()
    if not key:
        raise ConfigError(f"--set {text!r}: empty key", text)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def schema_rows(cls: type | None = None, prefix: str = "") -> list[dict[str, Any]]:
    """Every key of the schema with its default, unit, allowed range and meaning."""
    return schema.schema_rows(cls or Scenario, prefix)


def schema_markdown() -> str:
    """The configuration reference as a markdown table (``docs/configuration.md``)."""
    return schema.schema_markdown(Scenario, "Configuration reference", [
        "Generated from the schema by `cosim config --markdown` (a test checks that this "
        "file is up to date). Every key can be set in a scenario TOML file (nested tables "
        "as the key's dots show) or on the command line with `--set KEY=VALUE`.", ""])


def _to_toml(obj: _Section, comments: bool) -> str:
    return schema.to_toml(obj, comments, [
        "# cosim scenario: every key, its unit, allowed range and meaning.",
        "# Generated from the schema (cosim config); edit a copy and pass it to `cosim run`.",
        ""])
