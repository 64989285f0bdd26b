"""Golden runs: the CSV outputs of a handful of reference runs, byte for byte.

The hashes in ``tests/golden/hashes.json`` were recorded before the per-vehicle redesign
(issue 10); a refactoring that claims to preserve behaviour must leave every file of every case
bit-identical. The cases run with the first reading's settings
(``studies/presets/first_reading.toml``: no range sensor, the legacy soft gap, ghost
collisions, ...), so the hashes keep holding after the defaults changed (issue 11): the old
options reproduce the old outputs. The cases cover PER 0 / 0.5, r = 1 / 9, the SMPC and the
linear baseline, a Gilbert-Elliott channel with uniform latency and the C-V2X IPG chain,
predictions on. Two deliberate re-records since: ``linear_ipg_r2`` (2026-12-23), when
``controller.linear.use_beliefs = true`` began to take the feed-forward from the belief's
prediction instead of the last packet (every other case unchanged); and ``metrics.csv`` of
``linear_per0_r1`` and ``linear_per05_r9`` (2026-12-23), whose ``gp_fits`` went from 2,700 to 0
when senders whose GP no receiver can use stopped fitting one (every other byte unchanged).

Bit identity holds for one set of numerical libraries: when the installed numpy, scipy, piqp,
simpy or pandas differ from the recorded ones the test is skipped (saying which), because a
different BLAS or solver build may change the last bits. Re-record deliberately, after checking
why outputs changed: ``PYTHONPATH=. python tests/test_golden.py --record`` (from the
repository root).
"""

from __future__ import annotations

import hashlib
import json
import sys
from importlib import metadata
from pathlib import Path

import pytest

import cosim
from tests.conftest import first_reading

HASHES = Path(__file__).parent / "golden" / "hashes.json"
LIBRARIES = ("numpy", "scipy", "piqp", "simpy", "pandas")
DURATION_S = 30.0
TRIAL = 3

CASES: dict[str, dict] = {
    "smpc_per0_r1": {},
    "smpc_per0_r9": {"topology.r": 9},
    "smpc_per05_r1": {"channel.per": 0.5},
    "smpc_per05_r9": {"channel.per": 0.5, "topology.r": 9, "output.predictions": True},
    "linear_per0_r1": {"controller.name": "linear"},
    "linear_per05_r9": {"controller.name": "linear", "channel.per": 0.5, "topology.r": 9},
    "smpc_ge_r3": {"channel.model": "gilbert_elliott", "channel.p_gb": 0.1, "channel.p_bg": 0.4,
                   "topology.r": 3, "channel.latency_model": "uniform",
                   "channel.latency_min_s": 0.0, "channel.latency_max_s": 0.05},
    "linear_ipg_r2": {"controller.name": "linear", "channel.model": "ipg_markov",
                      "topology.r": 2, "controller.linear.use_beliefs": True},
}
"""Reference runs (overrides of the defaults; 30 s, trial 3)."""


def _versions() -> dict[str, str]:
    return {name: metadata.version(name) for name in LIBRARIES}


def case_hashes(name: str, tmp: Path) -> dict[str, str]:
    """SHA-256 of every CSV file the case writes."""
    sc = first_reading(**{"duration_s": DURATION_S, "trial": TRIAL, **CASES[name]})
    files = cosim.run(sc).write(tmp / name)
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in files if p.suffix == ".csv"}


def _recorded() -> dict:
    return json.loads(HASHES.read_text())


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CASES))
def test_outputs_are_byte_identical_to_the_recorded_ones(name, tmp_path):
    rec = _recorded()
    diff = {k: (v, rec["versions"].get(k)) for k, v in _versions().items()
            if v != rec["versions"].get(k)}
    if diff:
        pytest.skip("golden hashes were recorded with other library versions: " + ", ".join(
            f"{k} {now} (recorded {then})" for k, (now, then) in diff.items()))
    assert case_hashes(name, tmp_path) == rec["cases"][name]


if __name__ == "__main__":  # PYTHONPATH=. python tests/test_golden.py --record
    if sys.argv[1:] != ["--record"]:
        sys.exit("usage: python tests/test_golden.py --record")
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        cases = {name: case_hashes(name, Path(d)) for name in sorted(CASES)}
    HASHES.write_text(json.dumps({"versions": _versions(), "cases": cases}, indent=1,
                                 sort_keys=True) + "\n")
    print(f"recorded {len(cases)} cases in {HASHES}")
