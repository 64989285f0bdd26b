"""Conformance over the registries: every catalogued topology, every channel model, every
follower controller runs through one short scenario and keeps the basic invariants."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

import cosim
from cosim.config import TopologyConfig
from cosim.control import FOLLOWER_CONTROLLERS
from cosim.network.channel import LATENCY_MODELS, LOSS_MODELS
from cosim.topology import catalogue, load_topology

N = 10


def _short(**overrides):
    base = {"duration_s": 20.0, "controller.name": "linear", "topology.r": 3}
    base.update(overrides)
    return cosim.Scenario().with_overrides(base)


def _invariants(result):
    ts = result.timeseries
    sc = result.scenario
    assert len(ts) == round(sc.duration_s / sc.timing.control_period_s) * sc.platoon.n_vehicles
    assert np.isfinite(ts[["x_m", "v_mps", "a_mps2", "u_mps2"]].to_numpy()).all()
    assert (ts.v_mps >= 0.0).all()
    assert ts.a_mps2.between(sc.platoon.accel_min_mps2 - 1e-9,
                             sc.platoon.accel_max_mps2 + 1e-9).all()
    assert ts.u_mps2.between(sc.platoon.input_min_mps2, sc.platoon.input_max_mps2).all()


@pytest.mark.parametrize("name", sorted(catalogue()))
def test_every_catalogued_topology(name):
    g = load_topology(TopologyConfig(name=name, r=3), N)
    assert nx.number_of_selfloops(g) == 0
    assert all(g.in_degree(m) >= 1 for m in range(1, N))
    if all(u < v for u, v in g.edges):  # predecessor-only graphs
        assert g.in_degree(0) == 0
    r = cosim.run(_short(**{"topology.name": name, "channel.per": 0.2}))
    _invariants(r)
    assert len(r.links) == g.number_of_edges()


@pytest.mark.parametrize("model", sorted(LOSS_MODELS))
def test_every_loss_model(model):
    r = cosim.run(_short(**{"channel.model": model}))
    _invariants(r)
    assert 0.0 <= r.metric("delivery_ratio") <= 1.0


@pytest.mark.parametrize("model", sorted(LATENCY_MODELS))
def test_every_latency_model(tmp_path, model):
    extra = {}
    if model == "empirical":
        f = tmp_path / "lat.csv"
        f.write_text("latency_s\n0.01\n0.03\n0.12\n")
        extra["channel.latency_csv"] = str(f)
    r = cosim.run(_short(**{"channel.latency_model": model, "channel.latency_s": 0.02},
                         **extra))
    _invariants(r)


@pytest.mark.parametrize("controller", sorted(FOLLOWER_CONTROLLERS))
def test_every_follower_controller(controller):
    r = cosim.run(_short(**{"controller.name": controller, "channel.per": 0.3,
                            "duration_s": 10.0}))
    _invariants(r)
    assert r.metric("unsolved_ticks") == 0
