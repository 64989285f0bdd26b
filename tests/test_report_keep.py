"""studies/report.py --keep-missing: rerunning a few studies keeps the other sections."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _report():
    spec = importlib.util.spec_from_file_location("report", ROOT / "studies" / "report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_missing_sections_are_kept_in_place_and_regenerated_ones_replaced():
    old = ["# T", "", "d", "", "## Paper Fig. 4: ideal", "fig4", "## Study `latency`", "old",
           "## Study `bursty`", "b", "## Not available", "", "No merged outputs for: weights"]
    new = ["# T", "", "d", "", "## Study `latency`", "new"]
    out, still = _report().keep_missing(new, old, ["paper_fig4_ideal", "bursty", "weights"])
    assert still == ["weights"]  # nothing to keep for it
    assert "old" not in out and "new" in out
    body = [line for line in out if line.startswith("## ")]
    assert body == ["## Paper Fig. 4: ideal", "## Study `latency`", "## Study `bursty`"]
    assert any(line.startswith("Sections kept") and "paper_fig4_ideal, bursty" in line
               for line in out[:6])


def test_nothing_missing_changes_nothing():
    new = ["# T", "", "d", "", "## Study `latency`", "new"]
    out, still = _report().keep_missing(new, ["# T", "", "## Study `latency`", "old"], [])
    assert out == new and still == []


def test_the_report_order_wins_over_the_old_place():
    old = ["# T", "", "d", "", "## Study `b`", "b", "## Study `c`", "c"]
    new = ["# T", "", "d", "", "## Study `a`", "a"]
    out, _ = _report().keep_missing(new, old, ["b", "c"], order=["b", "a", "c"])
    assert [line for line in out if line.startswith("## ")] == [
        "## Study `b`", "## Study `a`", "## Study `c`"]
