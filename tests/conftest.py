"""Shared fixtures: small scenarios that keep the suite fast."""

from __future__ import annotations

import pytest

import cosim


def linear(**overrides) -> cosim.Scenario:
    """The paper's scenario with the linear baseline and the given dotted overrides."""
    base = {"controller.name": "linear"}
    base.update(overrides)
    return cosim.Scenario().with_overrides(base)


@pytest.fixture(scope="session")
def paper_linear_run():
    """The default 60 s, 10-vehicle paper run with the linear baseline (PER 0)."""
    return cosim.run(linear())
