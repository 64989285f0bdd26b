"""Directed wireless links: a loss process and a latency model per link.

Every directed link (sender -> receiver) owns its loss process and latency model and draws
from its own keyed random streams (:func:`cosim.rng.stream` with kinds ``loss`` and
``latency``, keyed by trial, sender and receiver).

Loss models (``channel.model``), the entries of the registry :data:`LOSS_MODELS` (each a
frozen parameter section, e.g. :class:`GilbertElliottParams`, and a factory):

* ``bernoulli``: i.i.d. loss with probability ``per`` (the paper's channel);
* ``gilbert_elliott``: a two-state (good/bad) Markov chain per link with transition
  probabilities ``p_gb``, ``p_bg`` per packet and loss probabilities ``loss_good``,
  ``loss_bad``; the first packet's state is drawn from the stationary distribution;
* ``ipg_markov``: the C-V2X inter-packet-gap (IPG) chain (``cosim/data/cv2x_ipg_matrix.csv``
  or ``ipg_matrix_csv``): row = current gap, column = next gap, in beacon slots; a gap of
  ``g`` slots is ``g - 1`` lost packets followed by a delivered one. It is run packet by
  packet as a chain on (previous gap, packets lost so far in the current gap), whose loss
  probability is the hazard ``P(G > k + 1 | G > k, previous gap)``; the first packet's state
  is drawn from that chain's stationary distribution;
* ``distance``: i.i.d. loss whose PER is read from a PER-vs-distance table
  (``distance_m``, ``distance_per``; linear in between, held beyond the ends) at the link's
  distance (passed by the engine as ``make_link(..., distance_m=...)``, or the edge attribute
  ``link_distance_m``).

Latency models (``channel.latency_model``, :data:`LATENCY_MODELS`): ``constant``
(``latency_s``), ``uniform`` on [``latency_min_s``, ``latency_max_s``], ``exponential``
(``latency_shift_s`` + an exponential of mean ``latency_exp_mean_s``) and ``empirical``
(inverse CDF of the samples in ``latency_csv``). Latencies are integer microseconds; every
model states its mean and 95th percentile (``mean_s``, ``p95_s``: the engine's default
freshness window allows the largest link's ``p95_s``).

The ``[channel]`` section (:class:`~cosim.config.ChannelConfig`) is generated from the two
registries: ``model`` and ``latency_model`` choose an entry, and every entry's parameters sit
side by side as flat keys (``channel.p_gb``, ``channel.latency_s``, ...). Every key can be set
per link as a topology edge attribute (``[[edge]] from = 0, to = 2, model =
"gilbert_elliott", p_gb = 0.05``): :func:`link_config` validates the link's settings by
building the chosen models' parameter sections from the edge's values over the global ones,
so an unknown or malformed attribute is a :class:`~cosim.schema.ConfigError` naming the edge
and the attribute.

Common random numbers: every model consumes a fixed number of uniforms per packet
(``draws_per_packet``) from the link's own streams whatever its state, and column 0 of the
loss draws decides the loss (lost when below the loss probability); the one exception is a
loss model that never loses (an i.i.d. link at PER 0), which draws nothing. Adding a link, a
model or a vehicle therefore never shifts another link's draws, and for one seed the packets
lost at a lower PER are a subset of those lost at a higher PER. The draws are taken in blocks
and each block's losses and latencies are computed at once, so :meth:`Link.transmit` is a list
lookup.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from ..registry import Entry, Registry
from ..schema import (
    ConfigError,
    KeyNames,
    Section,
    check_value,
    field_type,
    param,
    schema_section,
)

if TYPE_CHECKING:
    from ..config import ChannelConfig

__all__ = [
    "LossProcess",
    "LatencyModel",
    "BernoulliLoss",
    "GilbertElliottLoss",
    "IPGMarkovLoss",
    "ConstantLatency",
    "UniformLatency",
    "ExponentialLatency",
    "EmpiricalLatency",
    "BernoulliParams",
    "GilbertElliottParams",
    "IPGMarkovParams",
    "DistanceParams",
    "ConstantLatencyParams",
    "UniformLatencyParams",
    "ExponentialLatencyParams",
    "EmpiricalLatencyParams",
    "LinkSpec",
    "LOSS_MODELS",
    "LATENCY_MODELS",
    "LINK_ONLY_ATTRS",
    "EdgeNames",
    "LinkConfig",
    "Link",
    "US_PER_S",
    "link_config",
    "load_ipg_matrix",
    "load_latency_samples",
    "ipg_statistics",
    "distance_per",
    "make_link",
]

US_PER_S = 1_000_000

LINK_ONLY_ATTRS = ("link_distance_m",)
"""Edge attributes that are not ``[channel]`` keys: ``link_distance_m`` (m), the link's
distance for the ``distance`` model, overriding the one the engine passes."""

_ROW_SUM_TOL = 0.01


# --------------------------------------------------------------------------------------------
# Interfaces
# --------------------------------------------------------------------------------------------


@runtime_checkable
class LossProcess(Protocol):
    """The loss process of one link (stateful; its state carries over from block to block).

    What :class:`Link` and the engine use: ``draws_per_packet`` and :meth:`lost_block`; the
    analytic ``stationary_per`` and ``mean_burst_packets`` are what measured link statistics
    (:mod:`cosim.linkstats`) are compared with. The conformance suite checks every registered
    model against this contract.
    """

    draws_per_packet: int
    """Uniforms consumed per packet, whatever the state; column 0 decides the loss (0 only
    for a model that never loses a packet)."""

    def lost_block(self, u: np.ndarray) -> np.ndarray:
        """Loss of the next ``len(u)`` packets.

        Parameters
        ----------
        u : numpy.ndarray, shape (n_packets, draws_per_packet)
            The packets' uniform draws in [0, 1).

        Returns
        -------
        numpy.ndarray of bool, shape (n_packets,)
            True where the packet is lost.
        """
        ...

    @property
    def stationary_per(self) -> float:
        """Long-run fraction of packets lost (analytic)."""
        ...

    @property
    def mean_burst_packets(self) -> float:
        """Mean length of a run of consecutive losses, in packets (analytic)."""
        ...


@runtime_checkable
class LatencyModel(Protocol):
    """The latency of one link. ``draws_per_packet`` uniforms are consumed per packet.

    What :class:`Link` and the engine use: ``draws_per_packet``, :meth:`latency_block_us` and
    ``p95_s`` (the default freshness window, ``prediction.fresh_age_s = -1``, allows the
    largest link's ``p95_s``).
    """

    draws_per_packet: int
    """Uniforms consumed per packet (0 for a deterministic latency)."""

    def latency_block_us(self, u: np.ndarray) -> np.ndarray:
        """Latencies of the next ``len(u)`` packets.

        Parameters
        ----------
        u : numpy.ndarray, shape (n_packets, draws_per_packet)
            The packets' uniform draws in [0, 1).

        Returns
        -------
        numpy.ndarray of int64, shape (n_packets,)
            Latencies in integer microseconds, >= 0.
        """
        ...

    @property
    def mean_s(self) -> float:
        """Mean latency (s), analytic (before rounding to microseconds)."""
        ...

    @property
    def p95_s(self) -> float:
        """95th percentile of the latency (s), analytic (before rounding)."""
        ...


@dataclass(frozen=True, slots=True)
class LinkSpec:
    """What a model factory knows about its link.

    Parameters
    ----------
    sender, receiver : int
        The link's end points.
    distance_m : float or None
        The link's distance (m), if known.
    edge_attrs : frozenset of str
        The keys set on the topology edge (the others come from the global ``channel``).
    """

    sender: int
    receiver: int
    distance_m: float | None = None
    edge_attrs: frozenset[str] = frozenset()

    def name(self, attr: str) -> str:
        """How an error message names ``attr``: the edge attribute or the global key."""
        if attr in self.edge_attrs:
            return f"topology edge {self.sender}->{self.receiver}: attribute '{attr}'"
        return f"channel.{attr}"


def _to_us(latency_s: np.ndarray) -> np.ndarray:
    return np.rint(latency_s * US_PER_S).astype(np.int64)


# --------------------------------------------------------------------------------------------
# Loss processes
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class BernoulliLoss:
    """i.i.d. loss with probability ``per`` (the paper's channel; also the distance model).

    A link with ``per = 0`` never loses a packet and draws nothing (``draws_per_packet = 0``):
    a run whose links and sensors draw nothing does not depend on its seed or trial, which the
    study runner uses (``cosim.study.runner``, replicas).
    """

    per: float
    draws_per_packet: int = 1

    def __post_init__(self) -> None:
        if self.per <= 0.0:
            self.draws_per_packet = 0

    def lost_block(self, u: np.ndarray) -> np.ndarray:
        if not self.draws_per_packet:
            return np.zeros(len(u), dtype=bool)
        return u[:, 0] < self.per

    @property
    def stationary_per(self) -> float:
        return self.per

    @property
    def mean_burst_packets(self) -> float:
        """Bursts are geometric: mean ``1 / (1 - per)``."""
        return math.inf if self.per >= 1.0 else 1.0 / (1.0 - self.per)


@dataclass(slots=True)
class GilbertElliottLoss:
    """Two-state Markov loss: good/bad states with their own loss probabilities.

    Per packet ``n``: the state is updated first with draw ``u[n, 1]`` (packet 0: drawn from
    the stationary distribution, ``P(bad) = p_gb / (p_gb + p_bg)``; later packets: bad ->
    good when ``u < p_bg``, good -> bad when ``u < p_gb``), then the packet is lost when
    ``u[n, 0]`` is below the state's loss probability.

    Parameters
    ----------
    p_gb, p_bg : float
        Transition probabilities per packet, good -> bad and bad -> good.
    loss_good, loss_bad : float
        Loss probabilities in the good and bad states.
    """

    p_gb: float
    p_bg: float
    loss_good: float
    loss_bad: float
    draws_per_packet: int = 2
    _bad: bool | None = None

    @property
    def pi_bad(self) -> float:
        """Stationary probability of the bad state."""
        return self.p_gb / (self.p_gb + self.p_bg)

    def lost_block(self, u: np.ndarray) -> np.ndarray:
        us = u[:, 1]
        to_bad = (us < self.p_gb).tolist()
        to_good = (us < self.p_bg).tolist()
        bad = self._bad
        states = [False] * len(us)
        start = 0
        if bad is None:
            bad = bool(us[0] < self.pi_bad)
            states[0] = bad
            start = 1
        for i in range(start, len(states)):
            bad = not to_good[i] if bad else to_bad[i]
            states[i] = bad
        self._bad = bad
        return u[:, 0] < np.where(states, self.loss_bad, self.loss_good)

    @property
    def stationary_per(self) -> float:
        pb = self.pi_bad
        return (1.0 - pb) * self.loss_good + pb * self.loss_bad

    @property
    def mean_burst_packets(self) -> float:
        """``P(lost) / P(lost, next delivered)`` of the stationary chain."""
        pb = self.pi_bad
        pi = ((1.0 - pb), pb)
        loss = (self.loss_good, self.loss_bad)
        trans = ((1.0 - self.p_gb, self.p_gb), (self.p_bg, 1.0 - self.p_bg))
        ends = sum(pi[s] * loss[s] * sum(trans[s][t] * (1.0 - loss[t]) for t in (0, 1))
                   for s in (0, 1))
        per = self.stationary_per
        return math.inf if ends <= 0.0 and per > 0.0 else (per / ends if ends else 1.0)


class IPGMarkovLoss:
    """The inter-packet-gap Markov chain, run packet by packet.

    State: (previous gap ``g``, packets ``k`` lost so far in the current gap). The next packet
    is lost with probability ``q[g, k] = P(G > k + 1 | G > k, g)`` (draw ``u[n, 0]``); a
    delivery ends the current gap (of ``k + 1`` slots), which becomes the previous one. The
    first packet's state is drawn with ``u[0, 1]`` from the stationary distribution of this
    chain, ``w[g, k] ~ pi_g P(G > k | g)``; column 1 is unused afterwards.

    Parameters
    ----------
    matrix : numpy.ndarray, shape (m, m)
        Row-stochastic IPG transition matrix; entry ``[i, j]``: P(next gap = j + 1 slots |
        current gap = i + 1 slots).
    """

    __slots__ = ("matrix", "draws_per_packet", "_q", "_init_cdf", "_g", "_k", "_stats")

    def __init__(self, matrix: np.ndarray):
        p = np.asarray(matrix, dtype=float)
        m = len(p)
        self.matrix = p
        self.draws_per_packet = 2
        # survival S[g, k] = P(G > k | g), k = 0..m (reverse sums: exact for trailing zeros)
        surv = np.zeros((m, m + 1))
        surv[:, :m] = np.cumsum(p[:, ::-1], axis=1)[:, ::-1]
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(surv[:, :-1] > 0.0, surv[:, 1:] / surv[:, :-1], 0.0)
        self._q = np.clip(q, 0.0, 1.0).tolist()
        self._stats = ipg_statistics(p)
        w = self._stats["pi"][:, None] * surv[:, :-1]
        self._init_cdf = np.cumsum(w.ravel()) / w.sum()
        self._g = -1
        self._k = 0

    def lost_block(self, u: np.ndarray) -> np.ndarray:
        ul = u[:, 0].tolist()
        if self._g < 0:
            idx = int(np.searchsorted(self._init_cdf, u[0, 1], side="right"))
            idx = min(idx, len(self._init_cdf) - 1)
            self._g, self._k = divmod(idx, len(self.matrix))
        g, k, q = self._g, self._k, self._q
        out = [False] * len(ul)
        for i, x in enumerate(ul):
            if x < q[g][k]:
                out[i] = True
                k += 1
            else:
                g, k = k, 0
        self._g, self._k = g, k
        return np.array(out, dtype=bool)

    @property
    def stationary_per(self) -> float:
        """``1 - 1 / E[G]`` with ``G`` distributed as the stationary gap."""
        return float(self._stats["per"])

    @property
    def mean_burst_packets(self) -> float:
        """``(E[G] - 1) / P(G >= 2)``: a gap of ``g >= 2`` is a burst of ``g - 1``."""
        return float(self._stats["mean_burst"])


def ipg_statistics(matrix: np.ndarray) -> dict[str, Any]:
    """Analytic statistics of an IPG transition matrix.

    Parameters
    ----------
    matrix : numpy.ndarray, shape (m, m)
        Row-stochastic; gaps of 1..m slots.

    Returns
    -------
    dict
        ``pi`` (stationary gap distribution, shape (m,)), ``mean_gap`` (E[G], slots),
        ``per`` (``1 - 1/E[G]``), ``mean_burst`` (``(E[G] - 1) / P(G >= 2)``, packets; NaN
        when no gap exceeds one slot) and ``max_burst`` (``m - 1``, packets).
    """
    p = np.asarray(matrix, dtype=float)
    m = len(p)
    a = p.T - np.eye(m)
    a[-1] = 1.0
    b = np.zeros(m)
    b[-1] = 1.0
    pi = np.linalg.solve(a, b)
    gaps = np.arange(1, m + 1)
    mean_gap = float(pi @ gaps)
    p_burst = float(pi[1:].sum())
    return {"pi": pi, "mean_gap": mean_gap, "per": 1.0 - 1.0 / mean_gap,
            "mean_burst": (mean_gap - 1.0) / p_burst if p_burst > 0 else math.nan,
            "max_burst": m - 1}


def _read_rows(path: Path, what: str, key: str) -> list[list[str]]:
    try:
        text = path.read_text()
    except (FileNotFoundError, IsADirectoryError):
        raise ConfigError(f"{what}: no such file {str(path)!r}", key) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what}: cannot read {str(path)!r}: {exc}", key) from None
    rows = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            rows.append([c.strip() for c in line.split(",")])
    return rows


def _floats(cells: list[str]) -> list[float] | None:
    try:
        return [float(c) for c in cells]
    except ValueError:
        return None


def load_ipg_matrix(path: str | Path | None = None, key: str = "channel.ipg_matrix_csv"
                    ) -> np.ndarray:
    """Read an IPG transition matrix.

    Parameters
    ----------
    path : str or Path, optional
        A CSV file laid out like the packaged one (``#`` comments, a header row
        ``ipg,1,...,m``, then ``m`` rows ``g,p_g1,...,p_gm``), or a bare ``m x m`` numeric
        matrix. Empty or None: the packaged C-V2X matrix (``cosim/data/cv2x_ipg_matrix.csv``).
    key : str
        How error messages name the setting.

    Returns
    -------
    numpy.ndarray, shape (m, m)
        The matrix, each row normalised to sum to 1 (rows must sum to 1 within 0.01).

    Raises
    ------
    ConfigError
        Missing file, non-numeric or negative entries, a non-square matrix, rows not summing
        to 1, or a chain without a unique stationary distribution.
    """
    if path:
        p = Path(path)
        what = f"{key} = {str(path)!r}"
    else:
        p = Path(str(importlib.resources.files("cosim.data").joinpath("cv2x_ipg_matrix.csv")))
        what = f"packaged IPG matrix {p}"
    rows = _read_rows(p, key if path else what, key)
    if rows and _floats(rows[0][:1]) is None:
        rows = rows[1:]  # a header row (its first cell is not a number)
    values = []
    for i, r in enumerate(rows):
        v = _floats(r)
        if v is None:
            raise ConfigError(f"{what}: row {i + 1} is not numeric: {','.join(r)!r}", key)
        values.append(v)
    m = len(values)
    if m == 0:
        raise ConfigError(f"{what}: no matrix rows", key)
    if all(len(v) == m + 1 for v in values) and [v[0] for v in values] == list(range(1, m + 1)):
        values = [v[1:] for v in values]  # a label column 1..m
    if any(len(v) != m for v in values):
        raise ConfigError(f"{what}: expected a square {m} x {m} matrix (optionally with a "
                          "header row and a label column)", key)
    mat = np.array(values, dtype=float)
    if not np.all(np.isfinite(mat)) or np.any(mat < 0.0) or np.any(mat > 1.0):
        raise ConfigError(f"{what}: entries must be probabilities in [0, 1]", key)
    sums = mat.sum(axis=1)
    bad = np.flatnonzero(np.abs(sums - 1.0) > _ROW_SUM_TOL)
    if bad.size:
        raise ConfigError(f"{what}: row {bad[0] + 1} sums to {sums[bad[0]]:.4f}; rows must "
                          f"sum to 1 (within {_ROW_SUM_TOL})", key)
    mat = mat / sums[:, None]
    a = mat.T - np.eye(m)
    if m > 1 and np.linalg.matrix_rank(a) < m - 1:
        raise ConfigError(f"{what}: the chain has no unique stationary distribution (not "
                          "irreducible)", key)
    return mat


def distance_per(cfg: DistanceParams | ChannelConfig, distance_m: float) -> float:
    """PER of the ``distance`` model at ``distance_m`` (m): the table ``cfg.distance_m`` ->
    ``cfg.distance_per`` interpolated linearly, held beyond its ends."""
    return float(np.interp(distance_m, cfg.distance_m, cfg.distance_per))


# --------------------------------------------------------------------------------------------
# Latency models
# --------------------------------------------------------------------------------------------


@dataclass(slots=True)
class ConstantLatency:
    """Every packet is delayed by the same ``latency_s`` (s)."""

    latency_s: float
    draws_per_packet: int = 0

    def latency_block_us(self, u: np.ndarray) -> np.ndarray:
        return np.full(len(u), int(round(self.latency_s * US_PER_S)), dtype=np.int64)

    @property
    def mean_s(self) -> float:
        return self.latency_s

    @property
    def p95_s(self) -> float:
        """95th percentile (s): the default freshness allowance for this link."""
        return self.latency_s


@dataclass(slots=True)
class UniformLatency:
    """Latency uniform on [``min_s``, ``max_s``] (s)."""

    min_s: float
    max_s: float
    draws_per_packet: int = 1

    def latency_block_us(self, u: np.ndarray) -> np.ndarray:
        return _to_us(self.min_s + (self.max_s - self.min_s) * u[:, 0])

    @property
    def mean_s(self) -> float:
        return 0.5 * (self.min_s + self.max_s)

    @property
    def p95_s(self) -> float:
        return self.min_s + 0.95 * (self.max_s - self.min_s)


@dataclass(slots=True)
class ExponentialLatency:
    """Shifted exponential latency: ``shift_s + Exp(mean exp_mean_s)`` (s), by inverse CDF."""

    shift_s: float
    exp_mean_s: float
    draws_per_packet: int = 1

    def latency_block_us(self, u: np.ndarray) -> np.ndarray:
        return _to_us(self.shift_s - self.exp_mean_s * np.log1p(-u[:, 0]))

    @property
    def mean_s(self) -> float:
        return self.shift_s + self.exp_mean_s

    @property
    def p95_s(self) -> float:
        return self.shift_s + self.exp_mean_s * float(np.log(20.0))


class EmpiricalLatency:
    """Latency resampled from recorded samples by the inverse of their empirical CDF.

    Parameters
    ----------
    samples_s : array_like
        Latency samples (s), each >= 0; packet latency is ``sorted(samples)[floor(u n)]``.
    """

    __slots__ = ("samples_s", "draws_per_packet", "_sorted_us")

    def __init__(self, samples_s: np.ndarray):
        self.samples_s = np.sort(np.asarray(samples_s, dtype=float))
        self.draws_per_packet = 1
        self._sorted_us = _to_us(self.samples_s)

    def latency_block_us(self, u: np.ndarray) -> np.ndarray:
        n = len(self._sorted_us)
        idx = np.minimum((u[:, 0] * n).astype(np.int64), n - 1)
        return self._sorted_us[idx]

    @property
    def mean_s(self) -> float:
        return float(self.samples_s.mean())

    @property
    def p95_s(self) -> float:
        """95th percentile of the resampled latency: the smallest sample ``x`` with
        ``P(latency <= x) >= 0.95``, i.e. ``sorted(samples)[ceil(0.95 n) - 1]``."""
        n = len(self.samples_s)
        return float(self.samples_s[-(-95 * n // 100) - 1])


def load_latency_samples(path: str | Path, key: str = "channel.latency_csv") -> np.ndarray:
    """Read a one-column CSV of latencies in seconds (optional header row, ``#`` comments).

    Raises
    ------
    ConfigError
        Missing file, no samples, more than one column, non-numeric, negative, non-finite or
        > 10 s values.
    """
    rows = _read_rows(Path(path), key, key)
    what = f"{key} = {str(path)!r}"
    if rows and _floats(rows[0][:1]) is None:
        rows = rows[1:]  # a header row
    out = np.empty(len(rows))
    for i, r in enumerate(rows):
        v = _floats(r)
        if v is None or len(v) != 1:
            raise ConfigError(f"{what}: line {i + 1} of the data: expected one latency in "
                              f"seconds, got {','.join(r)!r}", key)
        out[i] = v[0]
    if not len(out):
        raise ConfigError(f"{what}: no latency samples", key)
    if not np.all(np.isfinite(out)) or np.any(out < 0.0) or np.any(out > 10.0):
        raise ConfigError(f"{what}: latencies must be finite, >= 0 and <= 10 s", key)
    return out


# --------------------------------------------------------------------------------------------
# Parameters (one frozen section per model; flat ``channel.*`` keys) and registries
# --------------------------------------------------------------------------------------------


@schema_section("channel.")
class BernoulliParams(Section):
    """Bernoulli loss."""

    per: float = param(0.0, "packet error rate (i.i.d. loss probability)", ge=0.0, le=1.0)


@schema_section("channel.")
class GilbertElliottParams(Section):
    """Gilbert-Elliott loss: a two-state (good/bad) Markov chain per link."""

    p_gb: float = param(0.1, "probability per packet of a good -> bad transition", ge=0.0,
                        le=1.0)
    p_bg: float = param(0.5, "probability per packet of a bad -> good transition (mean bad "
                        "sojourn 1/p_bg packets)", ge=0.0, le=1.0)
    loss_good: float = param(0.0, "loss probability in the good state", ge=0.0, le=1.0)
    loss_bad: float = param(1.0, "loss probability in the bad state", ge=0.0, le=1.0)

    def _check(self, names: KeyNames) -> None:
        if self.p_gb + self.p_bg <= 0.0:
            raise ConfigError(f"{names.label('p_gb')} and {names.label('p_bg')} are both 0: "
                              "the Gilbert-Elliott chain has no stationary distribution; "
                              "allowed: p_gb + p_bg > 0", names.key("p_gb"))


@schema_section("channel.")
class IPGMarkovParams(Section):
    """The C-V2X inter-packet-gap Markov chain."""

    ipg_matrix_csv: str = param("", "transition matrix CSV (rows = current inter-packet gap, "
                                "columns = next, in beacon slots); empty = the packaged C-V2X "
                                "matrix")


@schema_section("channel.")
class DistanceParams(Section):
    """i.i.d. loss with the PER of a PER-vs-distance table at the link's distance."""

    distance_m: tuple[float, ...] = param([0.0, 100.0, 200.0, 300.0], "breakpoints of the PER "
                                          "table, strictly increasing", unit="m", ge=0.0,
                                          le=1e5)
    distance_per: tuple[float, ...] = param([0.05, 0.2, 0.5, 0.9], "PER at the breakpoints "
                                            "(linear in between, held beyond the ends)",
                                            ge=0.0, le=1.0)

    def _check(self, names: KeyNames) -> None:
        d, p = self.distance_m, self.distance_per
        if not d or len(d) != len(p):
            raise ConfigError(f"{names.label('distance_m')} and {names.label('distance_per')} "
                              f"must be non-empty and of equal length (got {len(d)} and "
                              f"{len(p)})", names.key("distance_m"))
        if any(b <= a for a, b in zip(d, d[1:], strict=False)):
            raise ConfigError(f"{names.label('distance_m')} = {list(d)} must be strictly "
                              "increasing", names.key("distance_m"))


@schema_section("channel.")
class ConstantLatencyParams(Section):
    """Constant latency."""

    latency_s: float = param(0.0, "latency of every delivered packet", unit="s", ge=0.0,
                             le=10.0)


@schema_section("channel.")
class UniformLatencyParams(Section):
    """Uniform latency."""

    latency_min_s: float = param(0.0, "lower bound", unit="s", ge=0.0, le=10.0)
    latency_max_s: float = param(0.1, "upper bound (>= latency_min_s)", unit="s", ge=0.0,
                                 le=10.0)

    def _check(self, names: KeyNames) -> None:
        if self.latency_min_s > self.latency_max_s:
            raise ConfigError(f"{names.label('latency_min_s')} = {self.latency_min_s!r} s is "
                              f"greater than {names.label('latency_max_s')} = "
                              f"{self.latency_max_s!r} s; allowed: latency_min_s <= "
                              "latency_max_s", names.key("latency_min_s"))


@schema_section("channel.")
class ExponentialLatencyParams(Section):
    """Shifted exponential latency."""

    latency_shift_s: float = param(0.0, "shift (the minimum latency)", unit="s", ge=0.0,
                                   le=10.0)
    latency_exp_mean_s: float = param(0.01, "mean of the exponential part (mean latency = "
                                      "shift + this)", unit="s", ge=0.0, le=10.0)


@schema_section("channel.")
class EmpiricalLatencyParams(Section):
    """Latency resampled from recorded samples."""

    latency_csv: str = param("", "one-column CSV of latencies in seconds (optional header, # "
                             "comments), drawn by inverse CDF; required by this model")

    def _check_selected(self, names: KeyNames, selected_by: str) -> None:
        if not self.latency_csv:
            raise ConfigError(f"{names.label('latency_csv')}: required when {selected_by}",
                              names.key("latency_csv"))


def _bernoulli(p: BernoulliParams, spec: LinkSpec) -> BernoulliLoss:
    return BernoulliLoss(p.per)


def _gilbert_elliott(p: GilbertElliottParams, spec: LinkSpec) -> GilbertElliottLoss:
    return GilbertElliottLoss(p.p_gb, p.p_bg, p.loss_good, p.loss_bad)


def _ipg_markov(p: IPGMarkovParams, spec: LinkSpec) -> IPGMarkovLoss:
    return IPGMarkovLoss(load_ipg_matrix(p.ipg_matrix_csv, spec.name("ipg_matrix_csv")))


def _distance(p: DistanceParams, spec: LinkSpec) -> BernoulliLoss:
    if spec.distance_m is None:
        where = spec.name("model")
        raise ConfigError(f"{where}: the distance model needs the link's distance: the engine "
                          "passes make_link(..., distance_m=...), or set the edge attribute "
                          "link_distance_m", "channel.model")
    return BernoulliLoss(distance_per(p, spec.distance_m))


def _constant(p: ConstantLatencyParams, spec: LinkSpec) -> ConstantLatency:
    return ConstantLatency(p.latency_s)


def _uniform(p: UniformLatencyParams, spec: LinkSpec) -> UniformLatency:
    return UniformLatency(p.latency_min_s, p.latency_max_s)


def _exponential(p: ExponentialLatencyParams, spec: LinkSpec) -> ExponentialLatency:
    return ExponentialLatency(p.latency_shift_s, p.latency_exp_mean_s)


def _empirical(p: EmpiricalLatencyParams, spec: LinkSpec) -> EmpiricalLatency:
    return EmpiricalLatency(load_latency_samples(p.latency_csv, spec.name("latency_csv")))


LOSS_MODELS: Registry[Any, Callable[[Any, LinkSpec], LossProcess]] = Registry("loss model", (
    Entry("bernoulli", BernoulliParams, _bernoulli, "i.i.d."),
    Entry("gilbert_elliott", GilbertElliottParams, _gilbert_elliott, "two-state bursty"),
    Entry("ipg_markov", IPGMarkovParams, _ipg_markov, "C-V2X inter-packet-gap chain"),
    Entry("distance", DistanceParams, _distance, "PER vs distance table"),
))
"""Loss models by ``channel.model``: ``entry.factory(entry.params, link_spec) -> LossProcess``."""

LATENCY_MODELS: Registry[Any, Callable[[Any, LinkSpec], LatencyModel]] = Registry(
    "latency model", (
        Entry("constant", ConstantLatencyParams, _constant, "latency_s"),
        Entry("uniform", UniformLatencyParams, _uniform,
              "on [latency_min_s, latency_max_s]"),
        Entry("exponential", ExponentialLatencyParams, _exponential,
              "latency_shift_s + an exponential"),
        Entry("empirical", EmpiricalLatencyParams, _empirical, "resampled from latency_csv"),
    ))
"""Latency models by ``channel.latency_model``: ``entry.factory(entry.params, link_spec) ->
LatencyModel``."""


# --------------------------------------------------------------------------------------------
# Links
# --------------------------------------------------------------------------------------------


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
    distance_m : float, optional
        The link's distance (m), when known (informative).
    """

    __slots__ = ("sender", "receiver", "loss", "latency", "distance_m", "_loss_rng",
                 "_lat_rng", "_block", "_lost_blk", "_lat_blk", "_n", "_i", "sent", "lost")

    def __init__(self, sender: int, receiver: int, loss: LossProcess, latency: LatencyModel,
                 loss_rng: np.random.Generator, latency_rng: np.random.Generator,
                 block: int = 1024, distance_m: float | None = None):
        self.sender = sender
        self.receiver = receiver
        self.loss = loss
        self.latency = latency
        self.distance_m = distance_m
        self._loss_rng = loss_rng
        self._lat_rng = latency_rng
        self._block = int(block)
        self._lost_blk: list[bool] = []
        self._lat_blk: list[int] = []
        self._n = 0
        self._i = 0
        self.sent = 0
        self.lost = 0

    def _refill(self) -> None:
        b = self._block
        self._lost_blk = self.loss.lost_block(
            self._loss_rng.random((b, self.loss.draws_per_packet))).tolist()
        self._lat_blk = self.latency.latency_block_us(
            self._lat_rng.random((b, self.latency.draws_per_packet))).tolist()
        self._n = b
        self._i = 0

    def transmit(self) -> int | None:
        """Send the next packet: its latency in integer microseconds, or ``None`` if lost.

        Every packet consumes its draws whether it is lost or not.
        """
        i = self._i
        if i >= self._n:
            self._refill()
            i = 0
        self._i = i + 1
        self.sent += 1
        if self._lost_blk[i]:
            self.lost += 1
            return None
        return self._lat_blk[i]


@dataclass(frozen=True, slots=True)
class EdgeNames:
    """How messages name a link's settings: the edge's own attributes by the edge
    (``topology edge 0->2: attribute p_gb``), the others by their ``channel`` key; the
    error key is always the edge's (``topology edge 0->2.p_gb``)."""

    sender: int
    receiver: int
    edge_attrs: frozenset[str]

    @property
    def where(self) -> str:
        return f"topology edge {self.sender}->{self.receiver}"

    def label(self, name: str) -> str:
        if name in self.edge_attrs:
            return f"{self.where}: attribute {name}"
        return f"channel.{name}"

    def key(self, name: str) -> str:
        return f"{self.where}.{name}"  # the edge's setting is what is wrong


@dataclass(frozen=True, slots=True)
class LinkConfig:
    """The validated settings of one link.

    Parameters
    ----------
    loss_model, latency_model : str
        The registry names of its models.
    loss, latency : Section
        Their parameters (e.g. :class:`GilbertElliottParams`).
    distance_m : float or None
        The edge's ``link_distance_m`` attribute (m), if set.
    """

    loss_model: str
    loss: Any
    latency_model: str
    latency: Any
    distance_m: float | None = None


def _touched(registry: Registry, keys: Iterable[str]) -> list[str]:
    keys = set(keys)
    return [name for name, e in registry.items() if keys.intersection(e.param_names())]


def link_config(cfg: ChannelConfig, sender: int, receiver: int, attrs: Mapping[str, Any]
                ) -> LinkConfig:
    """The settings of one link: ``cfg`` with the edge's attributes applied, validated.

    The link's loss and latency models are chosen by ``model`` / ``latency_model`` (edge
    attribute, else ``cfg``); their parameter sections are built from the edge's values over
    ``cfg``'s, and so is that of every other model whose parameters the edge sets (values
    the edge does not set were validated with ``cfg``).

    Parameters
    ----------
    cfg : ChannelConfig
        The scenario's channel section.
    sender, receiver : int
        The edge.
    attrs : Mapping
        The edge's attributes: any ``[channel]`` key, or ``link_distance_m``.

    Returns
    -------
    LinkConfig
        The link's models, their parameters and the ``link_distance_m`` attribute (m), if
        given.

    Raises
    ------
    ConfigError
        Naming the edge and the attribute, for an unknown or malformed attribute.
    """
    where = f"topology edge {sender}->{receiver}"
    if not attrs:
        return LinkConfig(cfg.model, cfg.loss_params, cfg.latency_model, cfg.latency_params)
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    values = dict(attrs)
    for name in values:
        if name not in fields and name not in LINK_ONLY_ATTRS:
            raise ConfigError(f"{where}: unknown attribute {name!r}; allowed: "
                              f"{', '.join((*fields, *LINK_ONLY_ATTRS))}", f"{where}.{name}")
    dist = values.pop("link_distance_m", None)
    if dist is not None and (isinstance(dist, bool) or not isinstance(dist, int | float)
                             or not math.isfinite(dist) or not 0.0 <= dist <= 1e5):
        raise ConfigError(f"{where}: attribute 'link_distance_m' = {dist!r} is out of range; "
                          "allowed: a number >= 0.0 and <= 100000.0 (m)",
                          f"{where}.link_distance_m")
    dist = None if dist is None else float(dist)
    if not values:
        return LinkConfig(cfg.model, cfg.loss_params, cfg.latency_model, cfg.latency_params,
                          dist)
    names = EdgeNames(sender, receiver, frozenset(values))
    flat = {name: getattr(cfg, name) for name in fields}
    for name, f in fields.items():  # each value first (in schema order), then the models
        if name in values:
            flat[name] = check_value(names.label(name), names.key(name), values[name],
                                     field_type(type(cfg), f), f.metadata)
    models = []
    for selector, registry in (("model", LOSS_MODELS), ("latency_model", LATENCY_MODELS)):
        chosen = flat[selector]
        params = registry.check_flat(flat, chosen, names,
                                     f'{names.label(selector)} = "{chosen}"',
                                     only=_touched(registry, values))
        models += [chosen, params]
    return LinkConfig(*models, distance_m=dist)


def make_link(cfg: ChannelConfig, sender: int, receiver: int, attrs: Mapping[str, Any],
              loss_rng: np.random.Generator, latency_rng: np.random.Generator, *,
              distance_m: float | None = None, block: int = 1024) -> Link:
    """Build the link ``sender -> receiver`` from the channel config and its edge attributes.

    Parameters
    ----------
    cfg : ChannelConfig
        The scenario's channel section (global defaults of every link).
    sender, receiver : int
        The link's end points.
    attrs : Mapping
        The topology edge's attributes (per-link overrides of ``cfg`` keys, and
        ``link_distance_m``).
    loss_rng, latency_rng : numpy.random.Generator
        The link's keyed ``loss`` and ``latency`` streams.
    distance_m : float, optional
        The link's nominal distance (m): ``|x_s(0) - x_r(0)|``, i.e. ``|s - r|`` times the
        equilibrium spacing. Required by the ``distance`` model unless the edge sets
        ``link_distance_m`` (which takes precedence).
    block : int
        Packets per block of draws.

    Raises
    ------
    ConfigError
        Unknown or malformed edge attributes, an unreadable model file, or the distance model
        without a distance.
    """
    lc = link_config(cfg, sender, receiver, attrs)
    dist = lc.distance_m if lc.distance_m is not None else distance_m
    spec = LinkSpec(sender, receiver, None if dist is None else float(dist),
                    frozenset(attrs))
    loss = LOSS_MODELS[lc.loss_model].factory(lc.loss, spec)
    latency = LATENCY_MODELS[lc.latency_model].factory(lc.latency, spec)
    return Link(sender, receiver, loss, latency, loss_rng, latency_rng, block=block,
                distance_m=spec.distance_m)
