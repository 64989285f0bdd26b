"""The leader's reference speed profiles v0*(t).

Three profiles, chosen by ``leader.profile``:

* ``paper``: 27 m/s before 15 s, 0 until 30 s, 25 m/s after (the paper's shock wave);
* ``table``: piecewise table ``leader.table_time_s`` / ``leader.table_speed_mps``, held
  (``step``) or linearly interpolated (``linear``) between breakpoints;
* ``trace``: a CSV file with columns ``time_s,speed_mps`` (finite values, strictly increasing
  times, speeds >= 0), linearly interpolated and held after its last row.

Before its first breakpoint every profile holds its first speed. The platoon starts at the
profile's speed at t = 0, at the equilibrium gaps (standstill included).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import ConfigError, LeaderConfig

__all__ = ["SpeedProfile", "make_profile", "read_trace"]

PAPER_TIMES_S = (0.0, 15.0, 30.0)
PAPER_SPEEDS_MPS = (27.0, 0.0, 25.0)


@dataclass(frozen=True, slots=True)
class SpeedProfile:
    """A reference speed, piecewise constant (``step``) or piecewise linear (``linear``)."""

    times_s: np.ndarray
    speeds_mps: np.ndarray
    interpolation: str = "step"

    def speed_mps(self, t_s: float | np.ndarray) -> np.ndarray:
        """The reference speed at time(s) ``t_s``."""
        t = np.asarray(t_s, dtype=float)
        if self.interpolation == "linear":
            return np.interp(t, self.times_s, self.speeds_mps)
        idx = np.searchsorted(self.times_s, t, side="right") - 1
        return self.speeds_mps[np.clip(idx, 0, len(self.speeds_mps) - 1)]

    @property
    def initial_speed_mps(self) -> float:
        return float(self.speed_mps(0.0))


def read_trace(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read and validate a leader trace (CSV ``time_s,speed_mps``).

    Raises
    ------
    ConfigError
        Naming the file, the row and what is wrong.
    """
    path = Path(path)
    key = "leader.trace_csv"
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise ConfigError(f"{key}: cannot read {path}: {exc.strerror}", key) from None
    rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise ConfigError(f"{key}: {path} is empty", key)
    header = [h.strip() for h in rows[0]]
    if "time_s" not in header or "speed_mps" not in header:
        raise ConfigError(f"{key}: {path} must have a header with columns time_s,speed_mps "
                          f"(found {','.join(header)})", key)
    it, iv = header.index("time_s"), header.index("speed_mps")
    times, speeds = [], []
    for lineno, row in enumerate(rows[1:], start=2):
        try:
            t, v = float(row[it]), float(row[iv])
        except (ValueError, IndexError):
            raise ConfigError(f"{key}: {path} row {lineno}: not two numbers: "
                              f"{','.join(row)}", key) from None
        if not (math.isfinite(t) and math.isfinite(v)):
            raise ConfigError(f"{key}: {path} row {lineno}: non-finite value "
                              f"(time_s={row[it]}, speed_mps={row[iv]})", key)
        if v < 0.0:
            raise ConfigError(f"{key}: {path} row {lineno}: speed_mps = {v} < 0", key)
        if times and t <= times[-1]:
            raise ConfigError(f"{key}: {path} row {lineno}: time_s = {t} is not after the "
                              f"previous {times[-1]} (times must be strictly increasing)", key)
        times.append(t)
        speeds.append(v)
    if not times:
        raise ConfigError(f"{key}: {path} has no data rows", key)
    return np.array(times), np.array(speeds)


def make_profile(cfg: LeaderConfig, speed_max_mps: float = math.inf) -> SpeedProfile:
    """The reference profile a :class:`~cosim.config.LeaderConfig` describes."""
    if cfg.profile == "paper":
        times, speeds, interp = np.array(PAPER_TIMES_S), np.array(PAPER_SPEEDS_MPS), "step"
    elif cfg.profile == "table":
        times, speeds = np.array(cfg.table_time_s), np.array(cfg.table_speed_mps)
        interp = cfg.table_interpolation
    else:
        times, speeds = read_trace(cfg.trace_csv)
        interp = "linear"
    if speeds.max() > speed_max_mps:
        raise ConfigError(f"leader: reference speed {speeds.max()} m/s exceeds "
                          f"platoon.speed_max_mps = {speed_max_mps}", "platoon.speed_max_mps")
    times.setflags(write=False)
    speeds.setflags(write=False)
    return SpeedProfile(times, speeds, interp)
