"""Shared fixtures: small scenarios that keep the suite fast."""

from __future__ import annotations

from pathlib import Path

import pytest

import cosim

FIRST_READING = Path(__file__).resolve().parent.parent / "studies" / "presets" / \
    "first_reading.toml"
"""The first reading's settings (no range sensor, centred GP, slack 1e3, ghost collisions, ...):
the legacy problem that the golden cases and the tests of the old behaviour run with."""


def first_reading(**overrides) -> cosim.Scenario:
    """The first reading's scenario with the given dotted overrides."""
    return cosim.Scenario.from_toml(FIRST_READING).with_overrides(overrides)


def linear(**overrides) -> cosim.Scenario:
    """The paper's scenario with the linear baseline and the given dotted overrides."""
    base = {"controller.name": "linear"}
    base.update(overrides)
    return cosim.Scenario().with_overrides(base)


@pytest.fixture(scope="session")
def paper_linear_run():
    """The default 60 s, 10-vehicle paper run with the linear baseline (PER 0) and the perfect
    range sensor (its readings equal the truth)."""
    return cosim.run(linear(**{"sensor.model": "perfect"}))
