"""Directed wireless links: a loss process and a latency model per link.

Every directed link (sender -> receiver) owns its loss process and latency model and draws
from its own keyed random streams (:func:`cosim.rng.stream` with kinds ``loss`` and
``latency``, keyed by trial, sender and receiver). Each model consumes a fixed number of
uniform draws per packet, so adding a link, a model or a vehicle never shifts another link's
draws, and a packet is lost when its uniform draw falls below the loss probability: for one
seed, the packets lost at a lower PER are a subset of those lost at a higher PER.

Loss models and latency models are registries keyed by the name used in the config.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np

from ..config import ChannelConfig, ConfigError

__all__ = [
    "LossProcess",
    "LatencyModel",
    "BernoulliLoss",
    "ConstantLatency",
    "LOSS_MODELS",
    "LATENCY_MODELS",
    "Link",
    "US_PER_S",
]

US_PER_S = 1_000_000


class LossProcess(Protocol):
    """The loss process of one link. ``draws_per_packet`` uniforms are consumed per packet."""

    draws_per_packet: int

    def lost(self, u: np.ndarray) -> bool:
        """Whether the next packet is lost, given its ``draws_per_packet`` uniform draws."""
        ...


class LatencyModel(Protocol):
    """The latency of one link. ``draws_per_packet`` uniforms are consumed per packet."""

    draws_per_packet: int

    def latency_us(self, u: np.ndarray) -> int:
        """Latency of the next delivered packet (integer microseconds)."""
        ...


@dataclass(slots=True)
class BernoulliLoss:
    """i.i.d. loss with probability ``per`` (the paper's channel)."""

    per: float
    draws_per_packet: int = 1

    def lost(self, u: np.ndarray) -> bool:
        return bool(u[0] < self.per)


@dataclass(slots=True)
class ConstantLatency:
    """Every packet is delayed by the same ``latency_s``."""

    latency_s: float
    draws_per_packet: int = 0

    def latency_us(self, u: np.ndarray) -> int:
        return int(round(self.latency_s * US_PER_S))


def _bernoulli(cfg: ChannelConfig, attrs: Mapping[str, Any], key: str) -> BernoulliLoss:
    per = attrs.get("per", cfg.per)
    _check_prob(per, f"{key}.per")
    return BernoulliLoss(float(per))


def _constant(cfg: ChannelConfig, attrs: Mapping[str, Any], key: str) -> ConstantLatency:
    lat = attrs.get("latency_s", cfg.latency_s)
    if isinstance(lat, bool) or not isinstance(lat, int | float) or not 0.0 <= lat <= 10.0:
        raise ConfigError(f"{key}.latency_s = {lat!r} is out of range; allowed: >= 0.0 and "
                          "<= 10.0", f"{key}.latency_s")
    return ConstantLatency(float(lat))


def _check_prob(p: Any, key: str) -> None:
    if isinstance(p, bool) or not isinstance(p, int | float) or not 0.0 <= p <= 1.0:
        raise ConfigError(f"{key} = {p!r} is out of range; allowed: >= 0.0 and <= 1.0", key)


LOSS_MODELS: Mapping[str, Callable[..., LossProcess]] = MappingProxyType({
    "bernoulli": _bernoulli,
})
"""Loss-process factories by name: ``factory(channel_config, edge_attrs, key) -> process``."""

LATENCY_MODELS: Mapping[str, Callable[..., LatencyModel]] = MappingProxyType({
    "constant": _constant,
})
"""Latency-model factories by name: ``factory(channel_config, edge_attrs, key) -> model``."""


class Link:
    """One directed link: decides, packet by packet, loss and latency.

    Parameters
    ----------
    sender, receiver : int
        The link's end points.
    loss : LossProcess
        Its loss process (stateful per link).
    latency : LatencyModel
        Its latency model.
    loss_rng, latency_rng : numpy.random.Generator
        The link's own keyed streams.
    block : int
        Draws are taken from the streams in blocks of this many packets (the sequence of draws
        does not depend on the block size).
    """

    __slots__ = ("sender", "receiver", "loss", "latency", "_loss_rng", "_lat_rng", "_block",
                 "_u_loss", "_u_lat", "_i", "sent", "lost")

    def __init__(self, sender: int, receiver: int, loss: LossProcess, latency: LatencyModel,
                 loss_rng: np.random.Generator, latency_rng: np.random.Generator,
                 block: int = 1024):
        self.sender = sender
        self.receiver = receiver
        self.loss = loss
        self.latency = latency
        self._loss_rng = loss_rng
        self._lat_rng = latency_rng
        self._block = block
        self._u_loss = np.empty((0, loss.draws_per_packet))
        self._u_lat = np.empty((0, latency.draws_per_packet))
        self._i = 0
        self.sent = 0
        self.lost = 0

    def _refill(self) -> None:
        self._u_loss = self._loss_rng.random((self._block, self.loss.draws_per_packet))
        self._u_lat = self._lat_rng.random((self._block, self.latency.draws_per_packet))
        self._i = 0

    def transmit(self) -> int | None:
        """Send the next packet: its latency in microseconds, or ``None`` if it is lost.

        Every packet consumes its draws whether it is lost or not.
        """
        if self._i >= len(self._u_loss):
            self._refill()
        i = self._i
        self._i += 1
        self.sent += 1
        lat = self.latency.latency_us(self._u_lat[i])
        if self.loss.lost(self._u_loss[i]):
            self.lost += 1
            return None
        return lat


def make_link(cfg: ChannelConfig, sender: int, receiver: int, attrs: Mapping[str, Any],
              loss_rng: np.random.Generator, latency_rng: np.random.Generator) -> Link:
    """Build the link ``sender -> receiver`` from the channel config and its edge attributes."""
    key = f"topology edge {sender}->{receiver}" if attrs else "channel"
    model = attrs.get("model", cfg.model)
    if model not in LOSS_MODELS:
        raise ConfigError(f"{key}: unknown loss model {model!r}; known: "
                          f"{', '.join(LOSS_MODELS)}", "channel.model")
    lat_name = attrs.get("latency_model", getattr(cfg, "latency_model", "constant"))
    if lat_name not in LATENCY_MODELS:
        raise ConfigError(f"{key}: unknown latency model {lat_name!r}; known: "
                          f"{', '.join(LATENCY_MODELS)}", "channel.latency_model")
    loss = LOSS_MODELS[model](cfg, attrs, key)
    latency = LATENCY_MODELS[lat_name](cfg, attrs, key)
    return Link(sender, receiver, loss, latency, loss_rng, latency_rng)
