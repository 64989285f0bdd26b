"""Adding a plug-in touches one new module plus one registry entry (docs/extending.md).

A copy of the package gets a toy follower controller, a toy loss model, a toy sensor and a toy
metric, each as its own new module plus one entry (and its import) in the registry that lists
them; then a scenario using all four runs from that copy. The file count of the change is
asserted, so a design that needs more edits to add a plug-in fails here.
"""

from __future__ import annotations

import difflib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import cosim

PKG = Path(cosim.__file__).parent
TOPOLOGIES = PKG.parent / "topologies"

TOY_CONTROLLER = '''"""A toy follower controller: holds its speed."""

from ..schema import Section, param, schema_section
from ..vehicle import euler_rollout
from .base import Command, Observation

import numpy as np


@schema_section("controller.toy.")
class ToyConfig(Section):
    """A toy controller that holds its speed."""

    gain: float = param(0.0, "input per m/s of speed error", ge=0.0, le=10.0)


class ToyController:
    belief_mode = "hold"

    def __init__(self, scenario, vehicle, in_neighbors):
        self.n = scenario.controller.horizon_steps
        self.ts = scenario.timing.control_period_s
        self.f = scenario.platoon.driveline_bandwidth_per_s

    def tick(self, obs: Observation) -> Command:
        xs, vs, as_ = euler_rollout(obs.x_m, obs.v_mps, obs.a_mps2, np.zeros(self.n),
                                    self.ts, self.f)
        return Command(0.0, vs, as_, xs)
'''

TOY_LOSS = '''"""A toy loss model: every k-th packet is lost."""

import numpy as np

from ..schema import Section, param, schema_section


@schema_section("channel.")
class EveryKthParams(Section):
    """Every k-th packet lost."""

    every_k: int = param(4, "every k-th packet is lost", ge=1, le=1000)


class EveryKth:
    draws_per_packet = 1

    def __init__(self, k):
        self.k, self.i = k, 0

    def lost_block(self, u):
        idx = self.i + np.arange(len(u))
        self.i += len(u)
        return (idx % self.k) == self.k - 1

    @property
    def stationary_per(self):
        return 1.0 / self.k

    @property
    def mean_burst_packets(self):
        return 1.0


def make_every_kth(p, spec):
    return EveryKth(p.every_k)
'''

TOY_SENSOR = '''"""A toy sensor: the own state and a fixed 50 m reading of the predecessor."""

from ..schema import Section, schema_section
from .sensor import Measurement


@schema_section("sensor.")
class FiftyParams(Section):
    """No parameters."""


class Fifty:
    def __init__(self, plant, vehicle):
        self.plant, self.i = plant, vehicle

    def measure(self, now_us):
        x, v, a = self.plant.state[self.i].tolist()
        return Measurement(x, v, a, 50.0, 0.0, 0.0) if self.i else Measurement(x, v, a)

    def known(self, heard):
        return tuple(sorted(set(heard) | {self.i - 1})) if self.i else heard


def make_fifty(p, plant, vehicle, stream):
    return Fifty(plant, vehicle)
'''

TOY_METRIC = '''"""A toy metric: the mean speed (functions of cosim.metrics.RunData)."""


def per_vehicle(d, i):
    return d.trace.v_mps[:, i].mean()


def platoon(d):
    return d.trace.v_mps.mean()
'''


def _add(path: Path, text: str) -> None:
    assert not path.exists(), path
    path.write_text(text)


def _insert(path: Path, after: str, lines: str) -> None:
    text = path.read_text()
    assert after in text, (path, after)
    path.write_text(text.replace(after, after + lines, 1))


def _changed(a: Path, b: Path) -> dict[str, int]:
    """Files added or changed from tree a to tree b, with their changed line counts."""
    out = {}
    for f in sorted(b.rglob("*.py")):
        rel = f.relative_to(b)
        old = a / rel
        new_lines = f.read_text().splitlines()
        if not old.exists():
            out[str(rel)] = len(new_lines)
            continue
        diff = [d for d in difflib.unified_diff(old.read_text().splitlines(), new_lines,
                                                lineterm="", n=0)
                if d[:1] in "+-" and not d.startswith(("+++", "---"))]
        if diff:
            out[str(rel)] = len(diff)
    return out


@pytest.mark.slow
def test_a_toy_controller_loss_model_and_metric_are_one_module_and_one_entry_each(tmp_path):
    before = tmp_path / "before" / "cosim"
    after = tmp_path / "after" / "cosim"
    ignore = shutil.ignore_patterns("__pycache__")
    for root in (before, after):
        shutil.copytree(PKG, root, ignore=ignore)
        shutil.copytree(TOPOLOGIES, root / "topologies", ignore=ignore)
    _add(after / "control" / "toy.py", TOY_CONTROLLER)
    _insert(after / "control" / "__init__.py", "from .params import LinearConfig, SMPCConfig\n",
            "from .toy import ToyConfig, ToyController\n")
    _insert(after / "control" / "__init__.py",
            'Entry("smpc", SMPCConfig, _smpc, "the paper\'s hybrid stochastic MPC"),\n',
            '        Entry("toy", ToyConfig, ToyController, "holds its speed"),\n')
    _add(after / "network" / "every_kth.py", TOY_LOSS)
    _insert(after / "network" / "channel.py",
            '    Entry("distance", DistanceParams, _distance, "PER vs distance table"),\n',
            '    Entry("every_kth", EveryKthParams, make_every_kth, "every k-th"),\n')
    _insert(after / "network" / "channel.py", "from ..registry import Entry, Registry\n",
            "from .every_kth import EveryKthParams, make_every_kth\n")
    _add(after / "parts" / "fifty.py", TOY_SENSOR)
    _insert(after / "parts" / "__init__.py", "from .sender import GPFits, Sender\n",
            "from .fifty import FiftyParams, make_fifty\n")
    _insert(after / "parts" / "__init__.py",
            '"and range rate of now at every tick"),\n',
            '    Entry("fifty", FiftyParams, make_fifty, "always 50 m"),\n')
    _add(after / "metrics_toy.py", TOY_METRIC)
    _insert(after / "metrics.py", "from .control.base import SOURCE_CODES\n",
            "from . import metrics_toy\n")
    _insert(after / "metrics.py", "    return (\n",
            '        Metric("mean_speed_mps", "m/s", "mean speed", lambda d, i: '
            'metrics_toy.per_vehicle(d, i), metrics_toy.platoon),\n')

    changed = _changed(before, after)
    assert changed.keys() == {"control/toy.py", "control/__init__.py", "network/every_kth.py",
                              "network/channel.py", "parts/fifty.py", "parts/__init__.py",
                              "metrics_toy.py", "metrics.py"}, changed
    assert changed["control/__init__.py"] == 2   # the import and the entry
    assert changed["network/channel.py"] == 2    # the import and the entry
    assert changed["parts/__init__.py"] == 2     # the import and the entry
    assert changed["metrics.py"] == 2            # the import and the entry

    code = ("import cosim; sc = cosim.Scenario().with_overrides({'duration_s': 2.0, "
            "'controller.name': 'toy', 'channel.model': 'every_kth', 'channel.every_k': 3, "
            "'topology.r': 2, 'sensor.model': 'fifty'}); r = cosim.run(sc); "
            "print(r.metric('delivery_ratio'), r.metric('mean_speed_mps'), "
            "r.metric('max_accel_mps2'), r.timeseries.sensed_gap_m.max())")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=tmp_path, env={"PYTHONPATH": str(after.parent), "PATH": ""},
                       timeout=300)
    assert p.returncode == 0, p.stderr
    ratio, mean_speed, max_accel, sensed = map(float, p.stdout.split())
    assert sensed == 50.0
    assert ratio == 1 - 6 / 20  # 20 packets per link, packets 2, 5, ..., 17 lost
    assert mean_speed > 0.0 and max_accel < 0.5
    ref = subprocess.run([sys.executable, "-c", "import cosim; print(cosim.__file__)"],
                         capture_output=True, text=True, cwd=tmp_path,
                         env={"PYTHONPATH": str(after.parent), "PATH": ""}, timeout=60)
    assert Path(ref.stdout.strip()).parent == after  # the copy ran, not the installed one
