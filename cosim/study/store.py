"""The part store: one output part per run, written atomically; the study index.

On disk (``--out DIR``)::

    DIR/study.json                      the study and its expanded run index (what merge reads)
    DIR/parts/<run_id>/run.json         one finished run: settings, status, wall time, manifest
    DIR/parts/<run_id>/metrics.<ext>    ... plus timeseries, packets, predictions if kept
    DIR/parts/<run_id>.failed.json      a run that raised: error type, message, traceback

``<ext>`` is ``csv`` or ``parquet`` (the study's format, :mod:`cosim.tables`).

A part is written by the runner (never by a worker) into a temporary entry of ``parts/``
(``.tmp-<run_id>-<pid>-<random>-<host>``), flushed to disk, then renamed into place, so a part
is either complete or absent. A run whose part is present is done. Temporary entries of dead
runner processes on this host are removed by :func:`clean_stale_tmp`.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import uuid
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..config import ConfigError
from ..tables import write_bytes, write_table

if TYPE_CHECKING:  # pragma: no cover
    from .spec import RunSpec, Study

__all__ = ["FAILED", "INDEX", "PARTS", "check_out_dir", "clean_stale_tmp", "part_status",
           "read_index", "read_part_info", "write_index", "write_part", "write_replica"]

PARTS = "parts"
"""Sub-folder of the output folder holding the parts."""
INDEX = "study.json"
"""The study index in the output folder."""
FAILED = ".failed.json"
"""Suffix of a failure part (``parts/<run_id>.failed.json``)."""
_TMP = ".tmp-"


def check_out_dir(out: str | Path, key: str = "out_dir") -> None:
    """Raise :class:`~cosim.config.ConfigError` if ``out`` cannot be an output folder.

    Parameters
    ----------
    out : str or Path
        The output folder (need not exist yet).
    key : str
        The option that named it (``--out`` on the command line), named in the message.

    Raises
    ------
    ConfigError
        ``out``, or the first of its parents that exists, is not a folder.
    """
    path = Path(out)
    for candidate in (path, *path.parents):
        if candidate.exists() or candidate.is_symlink():
            if candidate.is_dir():
                return
            what = "it" if candidate == path else str(candidate)
            raise ConfigError(f"{key} {out}: {what} is an existing file, not a folder", key)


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


def part_status(parts: Path, run_id: str) -> str | None:
    """``"ok"``, ``"failed"`` or None (no part yet) for one run of ``parts``."""
    if (parts / run_id).is_dir():
        return "ok"
    if (parts / f"{run_id}{FAILED}").is_file():
        return "failed"
    return None


def read_part_info(parts: Path, run_id: str) -> dict[str, Any] | None:
    """The ``run.json`` of one run's ok part, or None (no ok part, or unreadable)."""
    try:
        return json.loads((parts / run_id / "run.json").read_text())
    except (OSError, ValueError):
        return None


def write_replica(parts: Path, source: RunSpec, spec: RunSpec) -> None:
    """Write ``spec``'s part as a replica of ``source``'s ok part (atomically, like a part).

    The table files are copied byte for byte; ``run.json`` is ``source``'s with ``spec``'s
    identity (run id, trial, overrides; in the manifest its configuration, hash, seed and
    trial), ``replica_of`` naming ``source`` and a wall time of 0. Only for a run that differs
    from ``source`` in nothing but the seed or the trial, ``source`` being seed-independent
    (see :mod:`cosim.study.runner`).
    """
    src = parts / source.run_id
    info = json.loads((src / "run.json").read_text())
    sc = spec.scenario
    manifest = dict(info.get("manifest", {}))
    manifest.update(config=sc.to_dict(), config_hash=sc.config_hash(), seed=sc.seed,
                    trial=sc.trial, replica_of=source.run_id,
                    timing={"wall_time_s": 0.0, "replica_of": source.run_id})
    info.update(run_id=spec.run_id, trial=spec.trial, overrides=dict(spec.overrides),
                wall_time_s=0.0, manifest=manifest)

    def copy_tables(tmp: Path) -> None:
        for f in sorted(src.iterdir()):
            if f.name != "run.json":
                shutil.copyfile(f, tmp / f.name)

    _write_ok_part(parts, spec.run_id, info, copy_tables)


def write_part(parts: Path, spec: RunSpec, outcome: Mapping[str, Any]) -> None:
    """Write one run's part atomically (temporary entry, fsync, rename).

    Parameters
    ----------
    parts : Path
        The ``parts`` folder.
    spec : RunSpec
        The run (its tables are written in its scenario's ``output.format``).
    outcome : Mapping
        What :func:`cosim.study.runner.execute` returned for it.
    """
    info = {"run_id": spec.run_id, "trial": spec.trial, "overrides": dict(spec.overrides),
            "status": outcome["status"], "error_type": outcome["error_type"],
            "error": outcome["error"], "traceback": outcome["traceback"],
            "wall_time_s": outcome["wall_time_s"], "host": outcome.get("host", ""),
            "manifest": outcome.get("manifest", {})}
    if outcome["status"] != "ok":
        body = (json.dumps(info, indent=2, sort_keys=True, default=str) + "\n").encode()
        write_bytes(parts / f"{spec.run_id}{FAILED}", body, tmp=parts / _tmp_name(spec.run_id))
        _fsync_dir(parts)
        return
    fmt = spec.scenario.output.format

    def write_tables(folder: Path) -> None:
        for name, df in outcome["tables"].items():
            write_table(df, folder, name, fmt)

    _write_ok_part(parts, spec.run_id, info, write_tables)


def _write_ok_part(parts: Path, run_id: str, info: Mapping[str, Any],
                   fill: Callable[[Path], None]) -> None:
    """Write an ok part atomically: ``fill`` writes the tables into a temporary folder, then
    ``run.json``, fsync, rename; a failure part of the run is removed (a retry that worked)."""
    body = (json.dumps(info, indent=2, sort_keys=True, default=str) + "\n").encode()
    tmp = parts / _tmp_name(run_id)
    tmp.mkdir()
    try:
        fill(tmp)
        write_bytes(tmp / "run.json", body)
        _fsync_dir(tmp)
        try:
            os.replace(tmp, parts / run_id)
        except OSError:
            if not (parts / run_id).is_dir():
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # a concurrent sweep wrote it first
        _fsync_dir(parts)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    (parts / f"{run_id}{FAILED}").unlink(missing_ok=True)


def clean_stale_tmp(parts: Path) -> int:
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


def write_index(out: Path, study: Study, specs: Sequence[RunSpec]) -> None:
    """Write ``out/study.json``: the study, its axes, kept tables, format and run index."""
    index = {"cosim": "study", "format": 1, "study": study.to_dict(),
             "axes": list(study.axis_keys), "outputs": list(study.outputs),
             "table_format": study.format,
             "runs": [{"run_id": s.run_id, "overrides": dict(s.overrides), "trial": s.trial}
                      for s in specs]}
    write_bytes(out / INDEX, (json.dumps(index, indent=1, sort_keys=True) + "\n").encode())


def read_index(out: Path) -> dict[str, Any]:
    """The study index of the output folder ``out`` (``table_format`` defaults to csv).

    Raises
    ------
    ConfigError
        Not a sweep folder, or an unreadable index.
    """
    path = Path(out) / INDEX
    try:
        index = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{out}: not a sweep folder (no {INDEX}; run `cosim sweep` "
                          "first)", str(out)) from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: unreadable: {exc}", str(path)) from None
    index.setdefault("table_format", "csv")
    return index
