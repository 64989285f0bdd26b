"""Keyed random streams: every stochastic part of a run draws from its own generator.

A stream is identified by ``(seed, trial, kind, sender, receiver)`` and never by a swept
setting (the PER, the topology, the latency), so that changing a setting never shifts another
stream's draws: runs that differ only in a setting see the same random numbers (common random
numbers), and comparisons across settings are paired. Generators are created on demand and
injected into the parts that need them; there is no global generator.
"""

from __future__ import annotations

from types import MappingProxyType

import numpy as np

__all__ = ["STREAM_KINDS", "stream"]

STREAM_KINDS = MappingProxyType({
    "loss": 1,         # per-link packet-loss draws
    "latency": 2,      # per-link latency draws
    "jitter": 3,       # per-vehicle beacon jitter
    "channel": 4,      # per-link channel-state draws (e.g. Gilbert-Elliott transitions)
    "sensor": 5,       # per-vehicle measurement noise
})
"""The kinds of stream; the number is part of the key (never reuse one)."""


def stream(seed: int, trial: int, kind: str, sender: int = 0, receiver: int = 0
           ) -> np.random.Generator:
    """The generator of one keyed stream.

    Parameters
    ----------
    seed : int
        The scenario's root seed.
    trial : int
        Trial index (sweeps vary it; everything else in the key is structural).
    kind : str
        One of :data:`STREAM_KINDS`.
    sender, receiver : int
        Vehicle ids of the link (or the vehicle, with ``receiver = 0``).
    """
    try:
        code = STREAM_KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown stream kind {kind!r}; known: {sorted(STREAM_KINDS)}") from None
    seq = np.random.SeedSequence(entropy=int(seed),
                                 spawn_key=(int(trial), code, int(sender), int(receiver)))
    return np.random.Generator(np.random.PCG64(seq))
