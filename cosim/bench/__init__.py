"""Benchmarks (``cosim bench engine | gp | mpc | study``). Timings live here, never in tests.

Each benchmark module offers ``run_benchmark(quick=False, ...) -> dict`` and
``report_markdown(result) -> str``; figures are medians, with ratios against a baseline
measured in the same process.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from pathlib import Path

__all__ = ["run_bench", "BENCHMARKS"]

BENCHMARKS = ("engine", "gp", "mpc", "study")


def run_bench(what: str, extra: Sequence[str] = (), out: str | None = None,
              quick: bool = False) -> int:
    """Run one benchmark, print its markdown report and optionally write it to ``out``."""
    if what not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {what!r}; known: {', '.join(BENCHMARKS)}")
    mod = importlib.import_module(f"cosim.bench.{what}")
    kwargs = {}
    for item in extra:
        key, _, value = item.lstrip("-").partition("=")
        kwargs[key.replace("-", "_")] = value
    result = mod.run_benchmark(quick=quick, **kwargs)
    text = mod.report_markdown(result)
    print(text)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text)
    return 0
