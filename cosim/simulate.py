"""Run one scenario: build the simulation, run it, wrap the result."""

from __future__ import annotations

from .config import Scenario
from .engine import Simulation
from .results import RunResult

__all__ = ["run"]


def run(scenario: Scenario | None = None, *, miqp_dump=None) -> RunResult:
    """Run ``scenario`` (default: the paper's Fig. 4 case) and return its result."""
    scenario = scenario if scenario is not None else Scenario()
    sim = Simulation(scenario, miqp_dump=miqp_dump)
    trace = sim.run()
    return RunResult.from_trace(scenario, trace)
