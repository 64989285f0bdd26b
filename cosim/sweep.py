"""Studies: sweep axes x trials over a base scenario, run on any Executor, resumable.

A *study file* (TOML) names a base scenario, the axes to sweep and the number of trials::

    [study]
    name = "paper_fig7_eb"                # required
    description = "total EB duration vs PER x r"
    trials = 20                           # trial index 0..19 -> Scenario.trial (default 1)
    scenario = "base.toml"                # optional base scenario file, relative to this file
    outputs = ["metrics"]                 # tables kept per run: metrics (always), timeseries,
                                          # packets, predictions
    [base]                                # overrides of the base scenario (dotted or nested)
    "controller.name" = "smpc"
    [axes]                                # cartesian product, in file order
    "channel.per" = [0.0, 0.1, 0.2]
    "topology.r" = [1, 9]
    [[zip]]                               # axes that vary together (equal lengths);
    "channel.model" = ["bernoulli", "gilbert_elliott"]   # each group is one more factor
    "channel.p_gb" = [0.1, 0.05]

The runs are the product of the ``[axes]`` (each axis one factor) and the ``[[zip]]`` groups
(each group one factor), times ``trials``; each run applies ``[base]`` and its axis values
together to the base scenario (the ``scenario`` file, or the defaults), so rules tying two
keys are checked on each combination. Relative file paths in ``[base]``, ``[axes]`` and
``[[zip]]`` (keys ending in ``_csv``, and ``topology.name`` when it names an existing file)
resolve against the study file's folder, like paths inside a scenario file. ``study.outputs``
sets the scenario's ``output.*`` switches, so ``output.*`` and ``trial`` may not be set in
``[base]`` or swept.

Validation is strict and happens before anything runs: an unknown section or key, an axis
naming an unknown scenario key, an empty axis, zip axes of unequal lengths, a key given in
two places, or any expanded scenario the schema rejects is a :class:`~cosim.config.ConfigError`
that names it (``cosim sweep`` exits 2 with one line).

Run ids
-------
A run's id is the first 16 hex digits of :meth:`Scenario.config_hash` of its resolved scenario
(the trial included). It depends only on the run's settings, never on worker count, order or
sharding; two runs of a study resolving to the same scenario are an error. Absolute file paths
are part of the settings (moving a study whose runs name files gives those runs new ids), and
so is every schema key: a cosim version with a new key or default gives every run a new id,
so resuming with it reruns the study (the old parts stay, unused).

On disk (``--out DIR``)
-----------------------
::

    DIR/study.json                  the study and its expanded run index (what merge reads)
    DIR/parts/<run_id>/run.json     one finished run: settings, status, wall time, manifest
    DIR/parts/<run_id>/metrics.csv  ... plus timeseries.csv, packets.csv, predictions.csv
    DIR/parts/<run_id>.failed.json  a run that raised: error type, message, traceback
    DIR/runs.csv, metrics.csv, [timeseries.csv], manifest.json      written by merge

A part is written by the runner (never by a worker) into a temporary entry of ``parts/``
(``.tmp-<run_id>-<pid>-<random>-<host>``), flushed to disk, then renamed into place, so a part
is either complete or absent. A run whose part is present is skipped: running the same command
again after Ctrl-C, a killed worker or a crashed machine resumes and ends with exactly the
results of an uninterrupted sweep. Temporary entries of dead runner processes on this host are
removed at the next start.

Failures
--------
A run that raises becomes a failure part (status ``failed``, error type and message), not a
crashed sweep. Failure parts count as done on resume (a run is a pure function of its scenario,
so it would fail again); ``--retry-failed`` reruns them (after fixing a missing file, say). An
error of the executor itself (a worker killed by the OOM killer, a lost Dask worker) is not a
result: the runner's own process pool is replaced and its pending runs resubmitted (at most
``max_restarts`` times); runs still unfinished are reported as lost and the command exits 1;
rerunning it resumes.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import multiprocessing
import os
import shutil
import signal
import socket
import sys
import threading
import time
import tomllib
import traceback
import uuid
from collections import deque
from collections.abc import Mapping, Sequence
from concurrent.futures import (
    FIRST_COMPLETED,
    BrokenExecutor,
    Executor,
    Future,
    ProcessPoolExecutor,
    wait,
)
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from .config import ConfigError, Scenario

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd

__all__ = [
    "OUTPUTS",
    "IncompleteStudyError",
    "RunSpec",
    "Study",
    "SweepReport",
    "add_commands",
    "execute",
    "merge",
    "parse_shard",
    "run_study",
    "select_shard",
]

OUTPUTS = ("metrics", "timeseries", "packets", "predictions")
"""Tables a study can keep per run (``metrics`` always)."""

_STUDY_KEYS = ("name", "description", "trials", "scenario", "outputs")
_SECTIONS = ("study", "base", "axes", "zip")
_PATH_SUFFIXES = (".toml", ".graphml", ".csv", ".txt")
_ID_LEN = 16
_PARTS = "parts"
_TMP = ".tmp-"
_FAILED = ".failed.json"


class IncompleteStudyError(RuntimeError):
    """``merge`` found runs of the study without a part (and ``partial`` was not set)."""


# --------------------------------------------------------------------------------------------
# The study
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSpec:
    """One run of a study: its id, its axis settings, its trial and the resolved scenario.

    Parameters
    ----------
    run_id : str
        16 hex digits of the resolved scenario's config hash (trial included).
    overrides : Mapping[str, Any]
        The swept keys and their resolved values (dotted keys, in axis order).
    trial : int
        Trial index (``Scenario.trial``).
    scenario : Scenario
        The scenario the run executes.
    """

    run_id: str
    overrides: Mapping[str, Any]
    trial: int
    scenario: Scenario


Axis = tuple[str, tuple[Any, ...]]


@dataclass(frozen=True, kw_only=True)
class Study:
    """A sweep: a base scenario, axes (cartesian), zip groups (vary together) and trials.

    Build it from a study file with :meth:`from_toml` or directly; expand it with :meth:`runs`
    (which validates every expanded scenario).

    Parameters
    ----------
    name : str
        Study name (default output folder ``out/<name>``).
    base : Scenario
        The base scenario (the study file's ``scenario``, or the defaults).
    overrides : tuple of (key, value)
        The ``[base]`` settings: dotted keys applied to ``base`` in every run, together with
        the run's axis values (so cross-key rules are checked on the combination).
    axes : tuple of (key, values)
        Cartesian axes, each a dotted scenario key and a non-empty tuple of values.
    zips : tuple of tuple of (key, values)
        Groups of axes of equal length that vary together; each group is one factor.
    trials : int
        Trials per setting, indices ``0 .. trials - 1``.
    outputs : tuple of str
        Tables kept per run (subset of :data:`OUTPUTS`; ``metrics`` always).
    description : str
        Free text.
    source : str
        The study file's text (kept in the merged manifest).
    path : str
        The study file it was read from ("" when built in Python).
    """

    name: str
    base: Scenario = field(default_factory=Scenario)
    overrides: tuple[tuple[str, Any], ...] = ()
    axes: tuple[Axis, ...] = ()
    zips: tuple[tuple[Axis, ...], ...] = ()
    trials: int = 1
    outputs: tuple[str, ...] = ("metrics",)
    description: str = ""
    source: str = ""
    path: str = ""

    def __post_init__(self) -> None:
        where = self.path or "study"
        if not isinstance(self.name, str) or not self.name.strip() or self.name in (
                ".", "..") or any(c in self.name for c in "/\\"):
            raise ConfigError(f"{where}: study.name = {self.name!r}: expected a non-empty name "
                              "without slashes (it names the default output folder)",
                              "study.name")
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or not (
                1 <= self.trials <= 2**31 - 1):
            raise ConfigError(f"{where}: study.trials = {self.trials!r} is out of range; "
                              "allowed: an integer >= 1", "study.trials")
        if not isinstance(self.base, Scenario):
            raise ConfigError(f"{where}: base must be a Scenario", "base")
        outputs = tuple(self.outputs)
        for name in outputs:
            if name not in OUTPUTS:
                raise ConfigError(f"{where}: study.outputs: unknown table {name!r}; allowed: "
                                  + ", ".join(OUTPUTS), "study.outputs")
        outputs = tuple(n for n in OUTPUTS if n in outputs or n == "metrics")
        object.__setattr__(self, "outputs", outputs)
        template = self.base.to_dict()
        overrides = tuple((k, _freeze(v)) for k, v in dict(self.overrides).items())
        for key, _ in overrides:
            _check_key(key, template, where, "[base]")
        seen: dict[str, str] = {k: "[base]" for k, _ in overrides}
        axes = tuple((k, _freeze(v)) for k, v in self.axes)
        zips = tuple(tuple((k, _freeze(v)) for k, v in g) for g in self.zips)
        for label, group in [("[axes]", (a,)) for a in axes] + [
                (f"[[zip]] #{i + 1}", g) for i, g in enumerate(zips)]:
            if not group:
                raise ConfigError(f"{where}: {label} is empty; give at least one axis", "zip")
            lengths = set()
            for key, values in group:
                _check_key(key, template, where, label)
                if seen.get(key) == "[base]":
                    raise ConfigError(f"{where}: '{key}' is set in [base] and swept in "
                                      f"{label}; give it in one place", key)
                if key in seen:
                    raise ConfigError(f"{where}: {label} '{key}' is already swept in "
                                      f"{seen[key]}; a key can vary in one place only", key)
                seen[key] = label
                if not isinstance(values, tuple) or not values:
                    raise ConfigError(f"{where}: {label} '{key}' must be a non-empty list of "
                                      "values", key)
                lengths.add(len(values))
            if len(lengths) > 1:
                detail = ", ".join(f"{k} has {len(v)}" for k, v in group)
                raise ConfigError(f"{where}: {label} axes must have equal lengths ({detail})",
                                  group[0][0])
        object.__setattr__(self, "overrides", overrides)
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "zips", zips)

    # -- construction ------------------------------------------------------------------------

    @classmethod
    def from_toml(cls, path: str | Path) -> Study:
        """Read a study file (see the module docstring for the format).

        Parameters
        ----------
        path : str or Path
            The study TOML file.

        Returns
        -------
        Study

        Raises
        ------
        ConfigError
            Unreadable file, unknown section or key, bad axis (message names it).
        """
        path = Path(path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such study file", str(path)) from None
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read the study file: {exc}", str(path)) from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}", str(path)) from None
        return cls.from_dict(data, base_dir=path.parent, source=text, path=str(path))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, base_dir: str | Path = ".",
                  source: str = "", path: str = "") -> Study:
        """Build a study from the parsed study file.

        Parameters
        ----------
        data : Mapping
            Sections ``study``, ``base``, ``axes``, ``zip`` as in the study file.
        base_dir : str or Path
            Folder that relative file paths resolve against.
        source, path : str
            The file text and name (kept for the manifest and messages).
        """
        where = path or "study"
        base_dir = Path(base_dir).resolve()
        for name in data:
            if name not in _SECTIONS:
                raise ConfigError(f"{where}: unknown section [{name}]; allowed: "
                                  + ", ".join(f"[{s}]" for s in _SECTIONS[:3]) + ", [[zip]]",
                                  name)
        head = data.get("study")
        if not isinstance(head, Mapping):
            raise ConfigError(f"{where}: missing [study] table (with at least name = ...)",
                              "study")
        for key in head:
            if key not in _STUDY_KEYS:
                raise ConfigError(f"{where}: unknown key 'study.{key}'; allowed keys in study: "
                                  + ", ".join(_STUDY_KEYS), f"study.{key}")
        if "name" not in head:
            raise ConfigError(f"{where}: study.name is required", "study.name")
        for key in ("name", "description", "scenario"):
            if key in head and not isinstance(head[key], str):
                raise ConfigError(f"{where}: study.{key}: expected a string, got "
                                  f"{head[key]!r}", f"study.{key}")
        outputs = head.get("outputs", ["metrics"])
        if not isinstance(outputs, list) or not all(isinstance(o, str) for o in outputs):
            raise ConfigError(f"{where}: study.outputs: expected a list of table names, got "
                              f"{outputs!r}", "study.outputs")
        if head.get("scenario"):
            scen_path = Path(head["scenario"])
            if not scen_path.is_absolute():
                scen_path = base_dir / scen_path
            base = Scenario.from_toml(scen_path)
        else:
            base = Scenario()
        overrides = _table(data.get("base", {}), "[base]", where, base_dir)
        axes_table = _table(data.get("axes", {}), "[axes]", where, base_dir)
        zip_list = data.get("zip", [])
        if isinstance(zip_list, Mapping):
            raise ConfigError(f"{where}: zip groups are [[zip]] tables (an array), not [zip]",
                              "zip")
        zips = tuple(tuple(_table(g, f"[[zip]] #{i + 1}", where, base_dir).items())
                     for i, g in enumerate(zip_list))
        return cls(name=head["name"], description=head.get("description", ""),
                   trials=head.get("trials", 1), outputs=tuple(outputs), base=base,
                   overrides=tuple(overrides.items()),
                   axes=tuple(axes_table.items()), zips=zips, source=source, path=path)

    # -- expansion ---------------------------------------------------------------------------

    @property
    def axis_keys(self) -> tuple[str, ...]:
        """The swept keys: the ``[axes]`` in order, then each zip group's keys."""
        return tuple(k for k, _ in self.axes) + tuple(k for g in self.zips for k, _ in g)

    def settings(self) -> dict[str, Any]:
        """What every run applies to :attr:`base`: ``output.*`` from :attr:`outputs`, then
        :attr:`overrides` (the run's axis values come on top)."""
        out: dict[str, Any] = {f"output.{name}": name in self.outputs
                               for name in OUTPUTS if name != "metrics"}
        out.update(self.overrides)
        return out

    def runs(self) -> list[RunSpec]:
        """Expand and validate every run (axes product x zip groups x trials, trial innermost).

        Returns
        -------
        list of RunSpec
            In expansion order (file order of the axes, trial innermost).

        Raises
        ------
        ConfigError
            An expanded scenario the schema rejects (the message names the settings), or two
            runs resolving to the same scenario.
        """
        where = self.path or "study"
        common = self.settings()
        factors: list[list[tuple[tuple[str, Any], ...]]] = [
            [((key, v),) for v in values] for key, values in self.axes]
        for group in self.zips:
            n = len(group[0][1])
            factors.append([tuple((k, vals[i]) for k, vals in group) for i in range(n)])
        specs: list[RunSpec] = []
        seen: dict[str, str] = {}
        keys = self.axis_keys
        for combo in itertools.product(*factors):
            setting = {k: v for factor in combo for k, v in factor}
            try:
                sc = self.base.with_overrides({**common, **setting})
            except ConfigError as exc:
                raise ConfigError(f"{where}: run {_describe(setting) or '(base)'}: {exc}",
                                  exc.key) from None
            flat = _flat(sc.to_dict())
            resolved = {k: flat[k] for k in keys}
            for trial in range(self.trials):
                run_sc = dataclasses.replace(sc, trial=trial)
                run_id = run_sc.config_hash()[:_ID_LEN]
                label = f"{_describe(setting)} trial={trial}".strip()
                if run_id in seen:
                    raise ConfigError(f"{where}: runs ({seen[run_id]}) and ({label}) resolve "
                                      "to the same scenario (a repeated axis value?)",
                                      keys[0] if keys else "study.trials")
                seen[run_id] = label
                specs.append(RunSpec(run_id=run_id, overrides=resolved, trial=trial,
                                     scenario=run_sc))
        return specs

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python description (JSON-ready), as stored in ``study.json``."""
        return {"name": self.name, "description": self.description, "trials": self.trials,
                "outputs": list(self.outputs), "base": self.base.to_dict(),
                "overrides": {k: _thaw(v) for k, v in self.overrides},
                "axes": {k: _thaw(v) for k, v in self.axes},
                "zip": [{k: _thaw(v) for k, v in g} for g in self.zips],
                "path": self.path, "source": self.source}


def _freeze(value: Any) -> Any:
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    return value


def _thaw(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_thaw(v) for v in value]
    return value


def _flat(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _table(table: Any, label: str, where: str, base_dir: Path) -> dict[str, Any]:
    """A study-file table flattened to dotted keys, with relative file paths resolved."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: {label} must be a table of KEY = VALUE", label)
    out: dict[str, Any] = {}

    def walk(node: Mapping[str, Any], prefix: str) -> None:
        for k, v in node.items():
            key = prefix + k
            if isinstance(v, Mapping):
                walk(v, key + ".")
                continue
            if key in out:
                raise ConfigError(f"{where}: {label} '{key}' is given twice", key)
            out[key] = v

    walk(table, "")
    sweep = label != "[base]"
    for key, value in out.items():
        _check_allowed(key, where, label)
        if sweep:
            if not isinstance(value, list):
                raise ConfigError(f"{where}: {label} '{key}' must be a list of values, got "
                                  f"{value!r}", key)
            if not value:
                raise ConfigError(f"{where}: {label} '{key}' is empty; give at least one "
                                  "value", key)
            out[key] = [_resolve_path(key, v, base_dir) for v in value]
        else:
            out[key] = _resolve_path(key, value, base_dir)
    return out


def _resolve_path(key: str, value: Any, base_dir: Path) -> Any:
    """Resolve a relative file path against the study's folder (same rule as scenario files)."""
    if not isinstance(value, str) or not value or Path(value).is_absolute():
        return value
    if key.endswith("_csv"):
        return str(base_dir / value)
    if key == "topology.name" and ("/" in value or value.endswith(_PATH_SUFFIXES)) and \
            (base_dir / value).exists():
        return str(base_dir / value)
    return value


def _check_allowed(key: str, where: str, label: str) -> None:
    """Keys the study itself controls may not be set or swept."""
    if key == "trial" or key.startswith("trial."):
        raise ConfigError(f"{where}: {label} '{key}': trials are set by study.trials", key)
    if key == "output" or key.startswith("output."):
        raise ConfigError(f"{where}: {label} '{key}': the kept tables are set by "
                          "study.outputs", key)


def _check_key(key: str, template: Mapping[str, Any], where: str, label: str) -> None:
    """Raise ConfigError unless ``key`` names a scenario value (not a section)."""
    _check_allowed(key, where, label)
    parts = key.split(".")
    node: Any = template
    for i, part in enumerate(parts):
        if not isinstance(node, Mapping):
            raise ConfigError(f"{where}: {label} unknown key '{key}' ('{'.'.join(parts[:i])}' "
                              "is not a section)", key)
        if part not in node:
            prefix = ".".join(parts[:i])
            allowed = ", ".join(node)
            raise ConfigError(f"{where}: {label} unknown key '{key}'; allowed keys in "
                              f"{prefix or 'the top level'}: {allowed}", key)
        node = node[part]
    if isinstance(node, Mapping):
        raise ConfigError(f"{where}: {label} '{key}' is a section; set one of its keys", key)


def _describe(setting: Mapping[str, Any]) -> str:
    return " ".join(f"{k}={_cell(v)}" for k, v in setting.items())


def _cell(value: Any) -> Any:
    """An axis value as a table cell (lists become compact JSON)."""
    if isinstance(value, list | tuple):
        return json.dumps(_thaw(_freeze(value)), separators=(",", ":"))
    return value


def parse_shard(text: str | tuple[int, int] | None) -> tuple[int, int] | None:
    """Parse ``K/N`` (``0 <= K < N``): the shard of runs whose sorted-id index is K mod N.

    Raises
    ------
    ConfigError
        Not of that form.
    """
    if text is None:
        return None
    if isinstance(text, tuple):
        k, n = text
    else:
        try:
            k_txt, n_txt = text.split("/")
            k, n = int(k_txt), int(n_txt)
        except ValueError:
            raise ConfigError(f"--shard {text!r}: expected K/N with integers 0 <= K < N",
                              "--shard") from None
    if not (isinstance(k, int) and isinstance(n, int) and n >= 1 and 0 <= k < n):
        raise ConfigError(f"--shard {k}/{n}: expected 0 <= K < N", "--shard")
    return k, n


def select_shard(specs: Sequence[RunSpec], shard: tuple[int, int] | None) -> list[RunSpec]:
    """The runs of one shard, in sorted-id order (all runs when ``shard`` is None)."""
    ordered = sorted(specs, key=lambda s: s.run_id)
    if shard is None:
        return ordered
    k, n = shard
    return [s for i, s in enumerate(ordered) if i % n == k]


# --------------------------------------------------------------------------------------------
# Executing one run (in a worker) and writing its part (in the runner)
# --------------------------------------------------------------------------------------------


def execute(spec: RunSpec, outputs: Sequence[str] = ("metrics",)) -> dict[str, Any]:
    """Run one spec and return its outcome; never raises for an error of the run itself.

    Parameters
    ----------
    spec : RunSpec
        The run.
    outputs : sequence of str
        Tables to keep.

    Returns
    -------
    dict
        ``status`` ("ok" or "failed"), ``error_type``, ``error``, ``traceback``,
        ``wall_time_s``, ``tables`` (name -> CSV text) and ``manifest``.
    """
    t0 = time.perf_counter()
    out: dict[str, Any] = {"status": "ok", "error_type": "", "error": "", "traceback": "",
                           "tables": {}, "host": socket.gethostname()}
    try:
        from .simulate import run

        result = run(spec.scenario)
        tables = result.tables()
        for name in outputs:
            if name not in tables:
                raise RuntimeError(f"the run produced no {name} table")
            out["tables"][name] = tables[name].to_csv(index=False, lineterminator="\n")
        out["manifest"] = result.manifest()
    except Exception as exc:  # a failed run is a row, not a crash
        out.update(status="failed", error_type=type(exc).__name__, error=str(exc),
                   traceback=traceback.format_exc(), tables={},
                   manifest={"config": spec.scenario.to_dict(),
                             "config_hash": spec.scenario.config_hash()})
    out["wall_time_s"] = time.perf_counter() - t0
    return out


def _write_bytes(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _tmp_name(run_id: str) -> str:
    return f"{_TMP}{run_id}-{os.getpid()}-{uuid.uuid4().hex[:8]}-{socket.gethostname()}"


def _part_status(parts: Path, run_id: str) -> str | None:
    if (parts / run_id).is_dir():
        return "ok"
    if (parts / f"{run_id}{_FAILED}").is_file():
        return "failed"
    return None


def _write_part(parts: Path, spec: RunSpec, outcome: Mapping[str, Any]) -> None:
    """Write one run's part atomically (temporary entry, fsync, rename)."""
    info = {"run_id": spec.run_id, "trial": spec.trial, "overrides": dict(spec.overrides),
            "status": outcome["status"], "error_type": outcome["error_type"],
            "error": outcome["error"], "traceback": outcome["traceback"],
            "wall_time_s": outcome["wall_time_s"], "host": outcome.get("host", ""),
            "manifest": outcome.get("manifest", {})}
    body = (json.dumps(info, indent=2, sort_keys=True, default=str) + "\n").encode()
    tmp = parts / _tmp_name(spec.run_id)
    failed = parts / f"{spec.run_id}{_FAILED}"
    if outcome["status"] != "ok":
        _write_bytes(tmp, body)
        os.replace(tmp, failed)
        _fsync_dir(parts)
        return
    tmp.mkdir()
    try:
        for name, text in outcome["tables"].items():
            _write_bytes(tmp / f"{name}.csv", text.encode())
        _write_bytes(tmp / "run.json", body)
        _fsync_dir(tmp)
        try:
            os.replace(tmp, parts / spec.run_id)
        except OSError:
            if not (parts / spec.run_id).is_dir():
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # a concurrent sweep wrote it first
        _fsync_dir(parts)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if failed.exists():  # a retried failure that now succeeded
        failed.unlink(missing_ok=True)


def _clean_stale_tmp(parts: Path) -> int:
    """Remove temporary entries left by dead runner processes of this host; return the count."""
    host = socket.gethostname()
    removed = 0
    for entry in parts.iterdir():
        if not entry.name.startswith(_TMP):
            continue
        bits = entry.name.split("-", 4)
        if len(bits) != 5 or bits[4] != host or not bits[2].isdigit():
            continue
        pid = int(bits[2])
        try:
            os.kill(pid, 0)
            continue  # alive (ours or another sweep's)
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        if entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed += 1
    return removed


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    _write_bytes(tmp, text.encode())
    os.replace(tmp, path)


def _write_index(out: Path, study: Study, specs: Sequence[RunSpec]) -> None:
    index = {"cosim": "study", "format": 1, "study": study.to_dict(),
             "axes": list(study.axis_keys), "outputs": list(study.outputs),
             "runs": [{"run_id": s.run_id, "overrides": dict(s.overrides), "trial": s.trial}
                      for s in specs]}
    _atomic_text(out / "study.json", json.dumps(index, indent=1, sort_keys=True) + "\n")


# --------------------------------------------------------------------------------------------
# The runner
# --------------------------------------------------------------------------------------------


@dataclass
class SweepReport:
    """What a call of :func:`run_study` did.

    Attributes
    ----------
    name : str
        Study name.
    out_dir : Path
        Output folder.
    total : int
        Runs in the study.
    selected : int
        Runs in this shard (``total`` without sharding).
    skipped : int
        Selected runs whose part was already present.
    ok, failed : int
        Runs finished in this call, by status.
    lost : list of (run_id, str)
        Runs left unfinished by executor errors (rerun to resume).
    failures : list of (run_id, str)
        Runs that failed in this call, with their error.
    restarts : int
        Process-pool replacements after a broken pool.
    gave_up : bool
        The pool broke more than ``max_restarts`` times.
    complete : bool
        Every run of the study has a part now (merge can run).
    wall_time_s : float
        Duration of the call.
    """

    name: str
    out_dir: Path
    total: int
    selected: int
    skipped: int = 0
    ok: int = 0
    failed: int = 0
    lost: list[tuple[str, str]] = field(default_factory=list)
    failures: list[tuple[str, str]] = field(default_factory=list)
    restarts: int = 0
    gave_up: bool = False
    complete: bool = False
    wall_time_s: float = 0.0

    def summary(self) -> str:
        """One line for the terminal."""
        shard = "" if self.selected == self.total else f", {self.selected} in this shard"
        restarts = f"; {self.restarts} pool restart{'s' * (self.restarts != 1)}" \
            if self.restarts else ""
        lost = f"; {len(self.lost)} lost (rerun to resume)" if self.lost else ""
        return (f"cosim sweep {self.name}: {self.total} runs{shard}; {self.skipped} already "
                f"done; ran {self.ok + self.failed}: {self.ok} ok, {self.failed} failed"
                f"{restarts}{lost}; {self.wall_time_s:.1f} s; parts in "
                f"{self.out_dir / _PARTS}")


class _InlineExecutor(Executor):
    """Runs each call in the calling process at submit time (``jobs = 1``)."""

    def submit(self, fn, /, *args, **kwargs):
        fut: Future = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # pragma: no cover - execute() catches run errors
            if isinstance(exc, KeyboardInterrupt):
                raise
            fut.set_exception(exc)
        return fut


def _worker_init() -> None:
    """Pool workers leave Ctrl-C to the runner (which stops them), and exit when the runner
    is gone (killed with SIGKILL, say) instead of lingering."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True,
                     name="cosim-parent-watch").start()


def _exit_with_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(0.5)
    os._exit(1)


def _new_pool(workers: int) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(max_workers=workers, initializer=_worker_init,
                               mp_context=multiprocessing.get_context("spawn"))


def _stop_pool(pool: Executor) -> None:
    """Stop our own pool now: cancel queued calls and terminate busy workers."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        try:
            p.terminate()
        except Exception:  # pragma: no cover - already gone
            pass


class _Progress:
    """A one-line progress bar on stderr: done, failed, estimated time left."""

    def __init__(self, name: str, total: int, skipped: int, enabled: bool,
                 stream: TextIO | None = None):
        self.name, self.total, self.skipped, self.enabled = name, total, skipped, enabled
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = time.monotonic()
        self.last = 0.0
        self.drawn = False

    def update(self, ok: int, failed: int, restarts: int, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self.last < 0.2:
            return
        self.last = now
        done = ok + failed
        elapsed = now - self.t0
        eta = _fmt_duration(elapsed / done * (self.total - done)) if done else "--"
        width = max(10, min(30, shutil.get_terminal_size((80, 20)).columns - 75))
        filled = int(width * done / self.total) if self.total else width
        bar = "#" * filled + "." * (width - filled)
        extra = f"  restarts {restarts}" if restarts else ""
        skipped = f" (+{self.skipped} done before)" if self.skipped else ""
        line = (f"{self.name} [{bar}] {done}/{self.total}{skipped}  failed {failed}{extra}"
                f"  elapsed {_fmt_duration(elapsed)}  left {eta}")
        columns = shutil.get_terminal_size((80, 20)).columns
        self.stream.write(f"\r{line[:max(columns - 1, 20)]}\x1b[K")
        self.stream.flush()
        self.drawn = True

    def close(self) -> None:
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()


def _fmt_duration(seconds: float) -> str:
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


def _progress_default() -> bool:
    return sys.stderr.isatty() and "CI" not in os.environ


def run_study(study: Study, out_dir: str | Path, executor: Executor | None = None,
              jobs: int | None = None, shard: tuple[int, int] | str | None = None,
              progress: bool | None = None, *, retry_failed: bool = False,
              max_restarts: int = 3, max_pending: int | None = None) -> SweepReport:
    """Run a study's missing runs and write one part per run into ``out_dir/parts``.

    Every expanded scenario is validated before anything runs. Runs whose part is present are
    skipped (failure parts too, unless ``retry_failed``), so calling this again resumes.

    Parameters
    ----------
    study : Study
        The study.
    out_dir : str or Path
        Output folder (created).
    executor : concurrent.futures.Executor, optional
        Where to run (a process pool, ``distributed.Client(...).get_executor()``, ...). It is
        not shut down. If it breaks, its unfinished runs are reported as lost.
    jobs : int, optional
        Without ``executor``: worker processes of the runner's own pool (default: all cores);
        1 runs in this process. A broken own pool is replaced. Ignored with ``executor``.
    shard : (K, N) or "K/N", optional
        Run only the runs whose index in the sorted run-id list is K mod N.
    progress : bool, optional
        Progress bar on stderr (default: when stderr is a terminal and ``CI`` is unset).
    retry_failed : bool
        Rerun runs that have a failure part.
    max_restarts : int
        Own-pool replacements before giving up.
    max_pending : int, optional
        Runs submitted but unfinished at any time (default: 2 x jobs for the own pool, all
        for a given executor).

    Returns
    -------
    SweepReport

    Raises
    ------
    ConfigError
        Invalid study, shard or jobs.
    """
    return _run_specs(study, study.runs(), out_dir, executor=executor, jobs=jobs, shard=shard,
                      progress=progress, retry_failed=retry_failed, max_restarts=max_restarts,
                      max_pending=max_pending)


def _run_specs(study: Study, specs: Sequence[RunSpec], out_dir: str | Path,
               executor: Executor | None, jobs: int | None,
               shard: tuple[int, int] | str | None, progress: bool | None,
               retry_failed: bool, max_restarts: int,
               max_pending: int | None) -> SweepReport:
    t_start = time.monotonic()
    shard = parse_shard(shard)
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise ConfigError(f"--jobs {jobs!r}: expected an integer >= 1", "--jobs")
    out = Path(out_dir)
    parts = out / _PARTS
    parts.mkdir(parents=True, exist_ok=True)
    _write_index(out, study, specs)
    _clean_stale_tmp(parts)
    selected = select_shard(specs, shard)
    report = SweepReport(name=study.name, out_dir=out, total=len(specs),
                         selected=len(selected))
    todo: deque[RunSpec] = deque()
    for spec in selected:
        status = _part_status(parts, spec.run_id)
        if status == "ok" or (status == "failed" and not retry_failed):
            report.skipped += 1
        else:
            todo.append(spec)

    owned = executor is None
    if owned:
        workers = min(jobs or os.cpu_count() or 1, max(len(todo), 1))
        make = (lambda: _InlineExecutor()) if workers == 1 else (lambda: _new_pool(workers))
        window = max_pending or (1 if workers == 1 else 2 * workers)
    else:
        window = max_pending or max(len(todo), 1)
    bar = _Progress(study.name, len(todo), report.skipped,
                    _progress_default() if progress is None else progress)
    ex: Executor | None = None
    pending: dict[Future, RunSpec] = {}
    outputs = study.outputs
    try:
        if todo:
            ex = make() if owned else executor
        while todo or pending:
            broken = False
            while todo and len(pending) < window:
                spec = todo.popleft()
                try:
                    fut = ex.submit(execute, spec, outputs)
                except BrokenExecutor:
                    todo.appendleft(spec)
                    broken = True
                    break
                pending[fut] = spec
            if not broken:
                done, _ = wait(list(pending), timeout=1.0, return_when=FIRST_COMPLETED)
                for fut in done:
                    spec = pending.pop(fut)
                    broken |= _collect(fut, spec, parts, report, todo)
            if broken:
                for fut, spec in list(pending.items()):
                    if fut.done():
                        _collect(fut, spec, parts, report, todo)
                    else:
                        fut.cancel()
                        todo.appendleft(spec)
                pending.clear()
                if not owned or report.restarts >= max_restarts:
                    report.gave_up = owned
                    report.lost += [(s.run_id, "executor broke before the run finished")
                                    for s in todo]
                    todo.clear()
                    break
                report.restarts += 1
                _stop_pool(ex)
                ex = make()
            bar.update(report.ok, report.failed, report.restarts)
        bar.update(report.ok, report.failed, report.restarts, force=True)
    except BaseException:
        for fut in pending:
            fut.cancel()
        if owned and ex is not None:
            _stop_pool(ex)
        raise
    finally:
        bar.close()
    if owned and ex is not None:
        ex.shutdown(wait=True)
    report.complete = all(_part_status(parts, s.run_id) for s in specs)
    report.wall_time_s = time.monotonic() - t_start
    return report


def _collect(fut: Future, spec: RunSpec, parts: Path, report: SweepReport,
             todo: deque[RunSpec]) -> bool:
    """Handle one finished future; return True when the executor is broken."""
    if fut.cancelled():
        todo.appendleft(spec)
        return False
    exc = fut.exception()
    if isinstance(exc, BrokenExecutor):
        todo.appendleft(spec)
        return True
    if exc is not None:
        if not isinstance(exc, Exception):
            raise exc
        report.lost.append((spec.run_id, f"{type(exc).__name__}: {exc}"))
        return False
    outcome = fut.result()
    _write_part(parts, spec, outcome)
    if outcome["status"] == "ok":
        report.ok += 1
    else:
        report.failed += 1
        report.failures.append((spec.run_id, f"{outcome['error_type']}: {outcome['error']}"))
    return False


# --------------------------------------------------------------------------------------------
# Merge
# --------------------------------------------------------------------------------------------


def _read_index(out: Path) -> dict[str, Any]:
    path = out / "study.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{out}: not a sweep folder (no study.json; run `cosim sweep` "
                          "first)", str(out)) from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: unreadable: {exc}", str(path)) from None


def merge(out_dir: str | Path, timeseries: bool = False, *, tables: Sequence[str] = (),
          partial: bool = False, write: bool = True) -> dict[str, pd.DataFrame]:
    """Concatenate a sweep's parts into study-level tables (and write them as CSV).

    Rows follow the study's expansion order (axes in file order, trial innermost), so the
    merged files are bit-identical whatever the worker count, order or sharding. Wall times
    appear only in ``runs.csv``.

    Parameters
    ----------
    out_dir : str or Path
        The sweep's output folder.
    timeseries : bool
        Also merge ``timeseries.csv`` (the study must keep it).
    tables : sequence of str
        Further kept tables to merge (``packets``, ``predictions``).
    partial : bool
        Merge even if some runs have no part yet (status ``missing`` in ``runs.csv``).
    write : bool
        Write ``runs.csv``, ``metrics.csv``, the other tables and ``manifest.json``.

    Returns
    -------
    dict of str to DataFrame
        ``runs``, ``metrics`` and each requested table.

    Raises
    ------
    ConfigError
        Not a sweep folder, or a requested table the study does not keep.
    IncompleteStudyError
        Runs without a part and ``partial`` is False.
    """
    import pandas as pd

    from .results import versions

    out = Path(out_dir)
    index = _read_index(out)
    axes: list[str] = index["axes"]
    kept: list[str] = index["outputs"]
    names = ["metrics"] + (["timeseries"] if timeseries else []) + [
        t for t in tables if t not in ("metrics", "timeseries")]
    for name in names:
        if name not in kept:
            raise ConfigError(f"{out}: the study does not keep {name} (study.outputs = "
                              f"{kept}); add it and rerun the sweep", name)
    parts = out / _PARTS
    run_rows = []
    frames: dict[str, list[pd.DataFrame]] = {n: [] for n in names}
    run_versions: list[dict[str, Any]] = []
    missing = []
    for run in index["runs"]:
        rid, trial = run["run_id"], run["trial"]
        keys = {"run_id": rid, **{a: _cell(run["overrides"][a]) for a in axes}, "trial": trial}
        status = _part_status(parts, rid)
        row = {**keys, "status": status or "missing", "error_type": "", "error": "",
               "wall_time_s": float("nan")}
        if status is None:
            missing.append(rid)
        else:
            info_path = parts / rid / "run.json" if status == "ok" else parts / f"{rid}{_FAILED}"
            info = json.loads(info_path.read_text())
            row.update(error_type=info.get("error_type", ""), error=info.get("error", ""),
                       wall_time_s=float(info.get("wall_time_s", float("nan"))))
            ver = info.get("manifest", {}).get("versions")
            if ver and ver not in run_versions:
                run_versions.append(ver)
            if status == "ok":
                for name in names:
                    df = pd.read_csv(parts / rid / f"{name}.csv",
                                     dtype={"vehicle": str} if name == "metrics" else None)
                    for pos, (col, val) in enumerate(keys.items()):
                        if col in df.columns:
                            raise ConfigError(f"axis column {col!r} clashes with a column of "
                                              f"{name}.csv", col)
                        df.insert(pos, col, val)
                    frames[name].append(df)
        run_rows.append(row)
    if missing and not partial:
        raise IncompleteStudyError(
            f"{out}: {len(missing)} of {len(index['runs'])} runs have no part yet (e.g. "
            f"{missing[0]}); finish the sweep (rerun it, or the missing shards) or merge "
            "with --partial")
    key_cols = ["run_id", *axes, "trial"]
    result: dict[str, pd.DataFrame] = {"runs": pd.DataFrame(
        run_rows, columns=[*key_cols, "status", "error_type", "error", "wall_time_s"])}
    for name in names:
        if frames[name]:
            result[name] = pd.concat(frames[name], ignore_index=True)
        else:
            cols = ["vehicle", "metric", "value"] if name == "metrics" else []
            result[name] = pd.DataFrame(columns=[*key_cols, *cols])
    if write:
        for name, df in result.items():
            _atomic_text(out / f"{name}.csv", df.to_csv(index=False, lineterminator="\n"))
        counts = result["runs"]["status"].value_counts()
        manifest = {"cosim": "merge", "study": index["study"], "runs": len(index["runs"]),
                    "ok": int(counts.get("ok", 0)), "failed": int(counts.get("failed", 0)),
                    "missing": len(missing), "tables": list(result),
                    "versions": versions(), "run_versions": run_versions,
                    "merged_at": datetime.now(UTC).isoformat(timespec="seconds")}
        _atomic_text(out / "manifest.json",
                     json.dumps(manifest, indent=2, sort_keys=True, default=str) + "\n")
    return result


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``sweep`` and ``merge`` sub-commands to a ``cosim`` sub-parser set.

    Parameters
    ----------
    subparsers
        The object returned by ``ArgumentParser.add_subparsers``.
    """
    s = subparsers.add_parser("sweep", help="run a study (axes x trials) in parallel; "
                              "resumable, one part per run",
                              description="Run the missing runs of a study file. Rerun the "
                              "same command to resume after an interruption.")
    s.add_argument("study", help="study TOML file")
    s.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: ./out/<study name>)")
    s.add_argument("-j", "--jobs", type=int, default=None, metavar="N",
                   help="worker processes (default: all cores; 1 = in this process; with "
                   "--dask-local: Dask workers)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--dask", metavar="ADDRESS", default=None,
                   help="run on the Dask scheduler at ADDRESS (needs dask[distributed])")
    g.add_argument("--dask-local", action="store_true",
                   help="run on a local Dask cluster (needs dask[distributed])")
    s.add_argument("--shard", metavar="K/N", default=None,
                   help="run only the runs whose index in the sorted run-id list is K mod N "
                   "(0 <= K < N), e.g. for job arrays")
    s.add_argument("--retry-failed", action="store_true",
                   help="rerun runs that failed before (default: a failure part counts as "
                   "done)")
    s.add_argument("--max-restarts", type=int, default=3, metavar="M",
                   help="replace a broken worker pool at most M times (default 3)")
    s.add_argument("--no-merge", action="store_true",
                   help="do not merge when the study is complete")
    s.add_argument("--dry-run", action="store_true",
                   help="validate and list the runs; run nothing")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_sweep)

    m = subparsers.add_parser("merge", help="concatenate a sweep's parts into runs.csv, "
                              "metrics.csv and manifest.json")
    m.add_argument("dir", help="the sweep's output folder")
    m.add_argument("--timeseries", action="store_true", help="also write timeseries.csv")
    m.add_argument("--table", dest="tables", action="append", default=[],
                   choices=("packets", "predictions"), help="also merge this kept table")
    m.add_argument("--partial", action="store_true",
                   help="merge even if some runs have no part yet (status missing)")
    m.set_defaults(func=_cmd_merge)


def _cmd_sweep(args: argparse.Namespace) -> int:
    study = Study.from_toml(args.study)
    shard = parse_shard(args.shard)
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: expected an integer >= 1", "--jobs")
    if args.dask and args.jobs is not None:
        raise ConfigError("--jobs does not apply to --dask ADDRESS (the cluster has its own "
                          "workers)", "--jobs")
    if args.max_restarts < 0:
        raise ConfigError(f"--max-restarts {args.max_restarts}: expected >= 0",
                          "--max-restarts")
    specs = study.runs()
    out = Path(args.out) if args.out else Path("out") / study.name
    if args.dry_run:
        keys = study.axis_keys
        print("\t".join(["run_id", *keys, "trial"]))
        for spec in select_shard(specs, shard) if shard else specs:
            print("\t".join([spec.run_id, *(str(_cell(spec.overrides[k])) for k in keys),
                             str(spec.trial)]))
        print(f"{len(specs)} runs; output folder {out}", file=sys.stderr)
        return 0
    progress = False if args.no_progress else None
    common = {"shard": shard, "progress": progress, "retry_failed": args.retry_failed,
              "max_restarts": args.max_restarts}
    if args.dask or args.dask_local:
        client = _dask_client(args.dask, args.jobs)
        try:
            slots = sum(client.nthreads().values()) or 1
            report = _run_specs(study, specs, out, executor=client.get_executor(pure=False),
                                jobs=None, max_pending=max(4 * slots, 100), **common)
        finally:
            cluster = getattr(client, "cluster", None) if args.dask_local else None
            client.close()
            if cluster is not None:
                cluster.close()
    else:
        report = _run_specs(study, specs, out, executor=None, jobs=args.jobs,
                            max_pending=None, **common)
    print(report.summary())
    for run_id, error in report.failures[:10]:
        print(f"  failed {run_id}: {error.splitlines()[0] if error else ''}")
    if len(report.failures) > 10:
        print(f"  ... and {len(report.failures) - 10} more (see runs.csv after merge)")
    if report.lost:
        what = (f"the worker pool broke {report.restarts + 1} times; "
                if report.gave_up else "")
        print(f"cosim: error: {what}{len(report.lost)} runs unfinished (e.g. "
              f"{report.lost[0][0]}: {report.lost[0][1]}); rerun the same command to resume",
              file=sys.stderr)
        return 1
    if report.complete and shard is None and not args.no_merge:
        merged = merge(out, timeseries="timeseries" in study.outputs)
        print(f"merged {len(merged['runs'])} runs into {out}/"
              + ", ".join(f"{n}.csv" for n in merged) + ", manifest.json")
    return 0


def _dask_client(address: str | None, jobs: int | None) -> Any:
    try:
        import distributed
    except ImportError:
        raise ImportError("--dask and --dask-local need the optional dependency "
                          "dask[distributed]: pip install 'cosim[dask]'") from None
    if address:
        return distributed.Client(address)
    cluster = distributed.LocalCluster(n_workers=jobs or os.cpu_count() or 1,
                                       threads_per_worker=1, processes=True)
    return distributed.Client(cluster)


def _cmd_merge(args: argparse.Namespace) -> int:
    try:
        merged = merge(args.dir, timeseries=args.timeseries, tables=args.tables,
                       partial=args.partial)
    except IncompleteStudyError as exc:
        print(f"cosim: error: {exc}", file=sys.stderr)
        return 1
    runs = merged["runs"]
    counts = runs["status"].value_counts()
    print(f"cosim merge: {len(runs)} runs ({int(counts.get('ok', 0))} ok, "
          f"{int(counts.get('failed', 0))} failed, {int(counts.get('missing', 0))} missing); "
          f"wrote " + ", ".join(f"{n}.csv" for n in merged) + f", manifest.json to {args.dir}")
    return 0


def _main(argv: Sequence[str] | None = None) -> int:
    """``python -m cosim.sweep sweep|merge ...``: the same commands as ``cosim``."""
    from .cli import main

    return main(argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_main())
