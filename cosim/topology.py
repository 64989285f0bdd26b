"""Information-flow topologies as networkx DiGraphs.

Edge direction: ``i -> n`` means "n receives i's beacons and uses them in its controller".
Nodes are vehicle ids ``0..n-1`` (0 = leader, ``n - 1`` = the last follower).

A topology is chosen by ``topology.name``: either a name from the catalogue (the files in the
repository's ``topologies/`` folder, installed as ``cosim.topologies``) or a path to a file:

* TOML: ``description = "..."`` and either ``builder = "<name>"`` with an optional
  ``[params]`` table (builder arguments, e.g. ``r = 2``; ``r`` defaults to ``topology.r``), or
  explicit ``[[edge]]`` tables with ``from``, ``to`` and optional per-link channel attributes
  (e.g. ``per = 0.2``);
* an edge list (``.txt`` / ``.csv``): one ``sender receiver`` pair per line (comma or space
  separated, ``#`` comments);
* GraphML (``.graphml``), node ids being vehicle ids; edge attributes are kept.

Every graph is validated: vehicle ids in range, no self-loops, and every follower hears at least
one vehicle unless ``topology.allow_isolated`` is set.
"""

from __future__ import annotations

import importlib.resources
import tomllib
from collections.abc import Callable, Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

import networkx as nx

from .config import ConfigError, TopologyConfig

__all__ = [
    "BUILDERS",
    "r_look_ahead",
    "predecessor_following",
    "predecessor_leader",
    "two_predecessor",
    "bidirectional",
    "look_ahead_behind",
    "leader_only",
    "catalogue",
    "load_topology",
    "validate",
    "in_neighbors",
]

KEY = "topology.name"


def _graph(n: int, edges, name: str) -> nx.DiGraph:
    g = nx.DiGraph(name=name)
    g.add_nodes_from(range(n))
    g.add_edges_from(edges)
    return g


def r_look_ahead(n: int, r: int) -> nx.DiGraph:
    """Each vehicle hears its ``r`` predecessors (fewer near the front)."""
    if r < 1:
        raise ConfigError(f"topology.r = {r} is out of range; allowed: >= 1", "topology.r")
    return _graph(n, ((i, m) for m in range(1, n) for i in range(max(0, m - r), m)),
                  f"{r}-look-ahead")


def predecessor_following(n: int) -> nx.DiGraph:
    """Each vehicle hears its immediate predecessor (1-look-ahead)."""
    return _graph(n, ((m - 1, m) for m in range(1, n)), "predecessor-following")


def predecessor_leader(n: int) -> nx.DiGraph:
    """Each vehicle hears its immediate predecessor and the leader."""
    edges = {(m - 1, m) for m in range(1, n)} | {(0, m) for m in range(1, n)}
    return _graph(n, sorted(edges), "predecessor-leader")


def two_predecessor(n: int) -> nx.DiGraph:
    """Each vehicle hears its two predecessors (2-look-ahead)."""
    g = r_look_ahead(n, min(2, n - 1))
    g.graph["name"] = "two-predecessor"
    return g


def bidirectional(n: int) -> nx.DiGraph:
    """Each vehicle hears its immediate predecessor and its immediate follower."""
    edges = [(m - 1, m) for m in range(1, n)] + [(m, m - 1) for m in range(1, n)]
    return _graph(n, edges, "bidirectional")


def look_ahead_behind(n: int, r: int, behind: int | None = None) -> nx.DiGraph:
    """r-look-ahead plus ``behind``-look-behind (default ``behind = r``)."""
    b = r if behind is None else behind
    if b < 0:
        raise ConfigError(f"topology params: behind = {b} must be >= 0", KEY)
    g = r_look_ahead(n, r)
    g.add_edges_from((i, m) for m in range(n) for i in range(m + 1, min(n, m + b + 1)))
    g.graph["name"] = f"{r}-look-ahead-{b}-look-behind"
    return g


def leader_only(n: int) -> nx.DiGraph:
    """Every follower hears only the leader."""
    return _graph(n, ((0, m) for m in range(1, n)), "leader-only")


BUILDERS: Mapping[str, Callable[..., nx.DiGraph]] = MappingProxyType({
    "r_look_ahead": r_look_ahead,
    "predecessor_following": predecessor_following,
    "predecessor_leader": predecessor_leader,
    "two_predecessor": two_predecessor,
    "bidirectional": bidirectional,
    "look_ahead_behind": look_ahead_behind,
    "leader_only": leader_only,
})
"""Graph builders by name; each takes ``n`` and its own keyword parameters."""

_BUILDER_PARAMS = MappingProxyType({
    "r_look_ahead": ("r",), "look_ahead_behind": ("r", "behind"),
})


def catalogue() -> dict[str, Path]:
    """Named topologies of the catalogue: name -> file."""
    root = importlib.resources.files("cosim.topologies")
    out = {}
    for entry in root.iterdir():
        p = Path(str(entry))
        if p.suffix in (".toml", ".graphml", ".txt", ".csv"):
            out[p.stem] = p
    return dict(sorted(out.items()))


def describe(path: Path) -> str:
    """The one-line description of a catalogue file (TOML ``description``, or a ``#`` line)."""
    if path.suffix == ".toml":
        with path.open("rb") as fh:
            return str(tomllib.load(fh).get("description", ""))
    for line in path.read_text().splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""


def load_topology(cfg: TopologyConfig, n: int) -> nx.DiGraph:
    """Resolve ``cfg.name`` (catalogue name or file path) into a validated graph."""
    name = cfg.name
    cat = catalogue()
    if name in cat:
        path = cat[name]
    else:
        path = Path(name)
        if not path.exists():
            raise ConfigError(f"{KEY}: {name!r} is neither a catalogue topology ("
                              f"{', '.join(cat)}) nor an existing file", KEY)
    g = _read_file(path, n, cfg)
    validate(g, n, allow_isolated=cfg.allow_isolated, source=str(path))
    return g


def _read_file(path: Path, n: int, cfg: TopologyConfig) -> nx.DiGraph:
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return _read_toml(path, n, cfg)
    if suffix == ".graphml":
        try:
            raw = nx.read_graphml(path)
        except Exception as exc:  # malformed XML and the like
            raise ConfigError(f"{path}: not a readable GraphML file: {exc}", KEY) from None
        g = nx.DiGraph(name=path.stem)
        g.add_nodes_from(range(n))
        for u, v, data in raw.edges(data=True):
            g.add_edge(_vehicle_id(u, path), _vehicle_id(v, path), **data)
        return g
    if suffix in (".txt", ".csv", ".edges", ".edgelist"):
        g = nx.DiGraph(name=path.stem)
        g.add_nodes_from(range(n))
        for lineno, line in enumerate(path.read_text().splitlines(), start=1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.replace(",", " ").split()
            if len(parts) != 2:
                raise ConfigError(f"{path} line {lineno}: expected 'sender receiver', got "
                                  f"{line!r}", KEY)
            g.add_edge(_vehicle_id(parts[0], path, lineno), _vehicle_id(parts[1], path, lineno))
        return g
    raise ConfigError(f"{path}: unknown topology file type {suffix!r} (use .toml, .graphml "
                      "or an edge list .txt/.csv)", KEY)


def _vehicle_id(token: Any, path: Path, lineno: int | None = None) -> int:
    where = f"{path}" + (f" line {lineno}" if lineno else "")
    try:
        value = int(str(token).strip().lstrip("v"))
    except ValueError:
        raise ConfigError(f"{where}: vehicle id {token!r} is not an integer", KEY) from None
    return value


def _read_toml(path: Path, n: int, cfg: TopologyConfig) -> nx.DiGraph:
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}", KEY) from None
    allowed = {"description", "builder", "params", "edge", "n_vehicles"}
    for k in data:
        if k not in allowed:
            raise ConfigError(f"{path}: unknown key '{k}'; allowed: {', '.join(sorted(allowed))}",
                              KEY)
    if "n_vehicles" in data and data["n_vehicles"] != n:
        raise ConfigError(f"{path}: written for n_vehicles = {data['n_vehicles']}, the scenario "
                          f"has platoon.n_vehicles = {n}", KEY)
    if ("builder" in data) == ("edge" in data):
        raise ConfigError(f"{path}: give either 'builder' or [[edge]] tables (exactly one)", KEY)
    if "builder" in data:
        builder = data["builder"]
        if builder not in BUILDERS:
            raise ConfigError(f"{path}: unknown builder {builder!r}; known: "
                              f"{', '.join(BUILDERS)}", KEY)
        params = dict(data.get("params", {}))
        accepted = _BUILDER_PARAMS.get(builder, ())
        for k, v in params.items():
            if k not in accepted:
                raise ConfigError(f"{path}: builder {builder!r} takes no parameter '{k}'"
                                  f" (accepted: {', '.join(accepted) or 'none'})", KEY)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"{path}: params.{k} must be an integer, got {v!r}", KEY)
        if "r" in accepted and "r" not in params:
            params["r"] = cfg.r
        g = BUILDERS[builder](n, **params)
        g.graph["name"] = path.stem
        return g
    edges = data["edge"]
    if not isinstance(edges, list):
        raise ConfigError(f"{path}: 'edge' must be an array of tables ([[edge]])", KEY)
    g = nx.DiGraph(name=path.stem)
    g.add_nodes_from(range(n))
    for i, e in enumerate(edges):
        if not isinstance(e, dict) or "from" not in e or "to" not in e:
            raise ConfigError(f"{path}: edge #{i + 1} needs 'from' and 'to'", KEY)
        attrs = {k: v for k, v in e.items() if k not in ("from", "to")}
        for k, v in attrs.items():  # per-link model files resolve against this file
            if k.endswith("_csv") and isinstance(v, str) and v and not Path(v).is_absolute():
                attrs[k] = str(path.parent / v)
        for k, v in (("from", e["from"]), ("to", e["to"])):
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"{path}: edge #{i + 1}: '{k}' must be a vehicle id, got "
                                  f"{v!r}", KEY)
        g.add_edge(e["from"], e["to"], **attrs)
    return g


def validate(g: nx.DiGraph, n: int, *, allow_isolated: bool = False, source: str = "topology"
             ) -> None:
    """Check a topology graph; raise :class:`ConfigError` naming the problem."""
    for node in g.nodes:
        if isinstance(node, bool) or not isinstance(node, int) or not 0 <= node < n:
            raise ConfigError(f"{source}: vehicle {node!r} is out of range (vehicle ids are "
                              f"0..{n - 1})", KEY)
    for u, v in g.edges:
        if u == v:
            raise ConfigError(f"{source}: self-loop {u} -> {v} (a vehicle cannot receive its "
                              "own beacons)", KEY)
    if not allow_isolated:
        deaf = [m for m in range(1, n) if g.in_degree(m) == 0]
        if deaf:
            raise ConfigError(f"{source}: follower(s) {deaf} hear nobody; add an edge or set "
                              "topology.allow_isolated = true", KEY)


def in_neighbors(g: nx.DiGraph, vehicle: int) -> tuple[int, ...]:
    """The vehicles ``vehicle`` hears, sorted by id."""
    return tuple(sorted(g.predecessors(vehicle)))
