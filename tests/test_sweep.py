"""Studies: expansion and validation, identical results whatever the executor, resume after
killed workers or a killed sweep, shards, failures as rows, merge."""

from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from cosim.cli import main as _main
from cosim.config import ConfigError, Scenario
from cosim.study import IncompleteStudyError, Study, merge, run_study

FAST_BASE = """\
[base]
duration_s = {duration}
"controller.name" = "linear"
gp.enabled = false
"""

TINY = """\
[study]
name = "tiny"
trials = 2
""" + FAST_BASE.format(duration=2.0) + """\
"sensor.model" = "perfect"
[axes]
"channel.per" = [0.0, 0.3]
"topology.r" = [1, 2]
"""

# 12 runs of 20 simulated seconds (~0.35 s each): long enough to kill something mid-sweep.
SLOW = """\
[study]
name = "slow"
trials = 3
""" + FAST_BASE.format(duration=20.0) + """\
[axes]
"channel.per" = [0.1, 0.4]
[[zip]]
"topology.r" = [1, 3]
"platoon.headway_s" = [0.6, 0.8]
"""


def _write(tmp: Path, body: str, name: str = "study.toml") -> Path:
    tmp.mkdir(parents=True, exist_ok=True)
    path = tmp / name
    path.write_text(body)
    return path


def _deterministic(out: Path) -> tuple[str, bytes]:
    """runs.csv without its wall-time column, and metrics.csv, as written by merge."""
    runs = pd.read_csv(out / "runs.csv").drop(columns="wall_time_s")
    return runs.to_csv(index=False), (out / "metrics.csv").read_bytes()


@pytest.fixture(scope="module")
def tiny_reference(tmp_path_factory):
    """The tiny study run in-process (``jobs = 1``) and merged."""
    root = tmp_path_factory.mktemp("tiny_ref")
    study = Study.from_toml(_write(root, TINY))
    report = run_study(study, root / "out", jobs=1, progress=False)
    assert (report.ok, report.failed, report.skipped, report.complete) == (8, 0, 0, True)
    merge(root / "out")
    return study, _deterministic(root / "out")


@pytest.fixture(scope="module")
def slow_reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("slow_ref")
    study = Study.from_toml(_write(root, SLOW))
    report = run_study(study, root / "out", jobs=1, progress=False)
    assert report.ok == 12
    merge(root / "out")
    return root / "study.toml", _deterministic(root / "out")


# -- expansion --------------------------------------------------------------------------------


def test_expansion_order_ids_and_resolved_values(tmp_path):
    study = Study.from_toml(_write(tmp_path, SLOW))
    runs = study.runs()
    assert len(runs) == 2 * 2 * 3
    assert study.axis_keys == ("channel.per", "topology.r", "platoon.headway_s")
    # file order of the factors, trial innermost; zipped keys vary together
    assert [(r.overrides["channel.per"], r.overrides["topology.r"], r.trial)
            for r in runs[:4]] == [(0.1, 1, 0), (0.1, 1, 1), (0.1, 1, 2), (0.1, 3, 0)]
    assert {(r.overrides["topology.r"], r.overrides["platoon.headway_s"]) for r in runs} == {
        (1, 0.6), (3, 0.8)}
    for r in runs:
        assert r.scenario.trial == r.trial
        assert r.run_id == r.scenario.config_hash()[:16]
        assert r.scenario.channel.per == r.overrides["channel.per"]
        assert not r.scenario.output.timeseries and not r.scenario.output.packets
    assert len({r.run_id for r in runs}) == len(runs)
    # ids depend on settings only: the same study with its factors in another order
    swapped = SLOW.replace('"channel.per" = [0.1, 0.4]', '"channel.per" = [0.4, 0.1]')
    other = Study.from_toml(_write(tmp_path / "b", swapped)).runs()
    assert [r.run_id for r in other] != [r.run_id for r in runs]
    assert sorted(r.run_id for r in other) == sorted(r.run_id for r in runs)
    # integers given for a float key resolve like the scenario does (0 -> 0.0): same ids
    ints = TINY.replace("[0.0, 0.3]", "[0, 0.3]")
    assert [r.run_id for r in Study.from_toml(_write(tmp_path / "c", ints)).runs()] == [
        r.run_id for r in Study.from_toml(_write(tmp_path / "d", TINY)).runs()]


def test_base_scenario_file_and_relative_paths(tmp_path):
    (tmp_path / "base.toml").write_text("duration_s = 3.0\n[platoon]\nn_vehicles = 4\n")
    (tmp_path / "trace.csv").write_text("time_s,speed_mps\n0,20\n10,22\n")
    path = _write(tmp_path, """\
[study]
name = "paths"
scenario = "base.toml"
outputs = ["timeseries"]
[base]
leader.profile = "trace"
[axes]
"leader.trace_csv" = ["trace.csv"]
""")
    study = Study.from_toml(path)
    (run,) = study.runs()
    assert run.scenario.duration_s == 3.0 and run.scenario.platoon.n_vehicles == 4
    assert run.scenario.leader.trace_csv == str((tmp_path / "trace.csv").resolve())
    assert study.outputs == ("metrics", "timeseries") and run.scenario.output.timeseries
    assert Study(name="x").runs()[0].scenario == Scenario().with_overrides(
        {"output.timeseries": False, "output.packets": False, "output.predictions": False})


# -- one result whatever runs it ------------------------------------------------------------


@pytest.mark.slow
def test_jobs_1_jobs_2_and_dask_give_identical_merged_results(tmp_path, tiny_reference):
    study, reference = tiny_reference
    report = run_study(study, tmp_path / "j2", jobs=2, progress=False)
    assert (report.ok, report.failed, report.restarts) == (8, 0, 0)
    merged = merge(tmp_path / "j2")
    assert _deterministic(tmp_path / "j2") == reference
    # trials draw different loss streams; PER 0 loses nothing
    m = merged["metrics"]
    lost = m[(m.metric == "packets_lost") & (m.vehicle == "all")]
    per = lost[lost["channel.per"] == 0.3].set_index(["topology.r", "trial"])["value"]
    assert per.loc[(1, 0)] != per.loc[(1, 1)] and per.min() > 0
    assert (lost[lost["channel.per"] == 0.0]["value"] == 0).all()
    runs = merged["runs"]
    assert list(runs.columns) == ["run_id", "channel.per", "topology.r", "trial", "status",
                                  "error_type", "error", "wall_time_s"]
    assert (runs.status == "ok").all()
    # PER 0 draws nothing: one trial per cell ran, the other is its replica (wall time 0)
    assert report.replicated == 2 and (runs.wall_time_s == 0).sum() == 2
    assert ((runs.wall_time_s > 0) | (runs["channel.per"] == 0.0)).all()

    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=2,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        report = run_study(study, tmp_path / "dask", executor=client.get_executor(),
                           progress=False)
    assert (report.ok, report.failed) == (8, 0)
    merge(tmp_path / "dask")
    assert _deterministic(tmp_path / "dask") == reference

    # the command line's own local cluster (worker processes)
    p = subprocess.run(_sweep_cmd(Path(study.path), tmp_path / "cli", "--dask-local", "--jobs",
                                  "1"), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "ran 8: 8 ok" in p.stdout and "merged 8 runs" in p.stdout
    assert _deterministic(tmp_path / "cli") == reference


def test_shards_together_are_the_full_study(tmp_path, tiny_reference):
    study, reference = tiny_reference
    out = tmp_path / "out"
    seen = []
    for k in range(3):
        report = run_study(study, out, jobs=1, shard=f"{k}/3", progress=False)
        seen.append(report.selected)
        assert report.ok == report.selected and report.skipped == 0
        assert report.complete == (k == 2)
        if k == 0:
            with pytest.raises(IncompleteStudyError, match="no part yet"):
                merge(out)
            partial = merge(out, partial=True, write=False)["runs"]
            assert (partial.status == "ok").sum() == report.selected
            assert (partial.status == "missing").sum() == 8 - report.selected
    assert sum(seen) == 8 and max(seen) - min(seen) <= 1
    merge(out)
    assert _deterministic(out) == reference
    again = run_study(study, out, jobs=1, progress=False)
    assert (again.skipped, again.ok, again.failed) == (8, 0, 0)
    with pytest.raises(ConfigError, match="--shard"):
        run_study(study, out, shard="3/3")


# -- nothing lost -----------------------------------------------------------------------------


def _children(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            kids += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return kids


def _workers(pid: int) -> list[int]:
    out = []
    for kid in _children(pid):
        try:
            if b"spawn_main" in Path(f"/proc/{kid}/cmdline").read_bytes():
                out.append(kid)
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _wait_for_parts(out: Path, n: int, proc: subprocess.Popen, timeout: float = 300) -> None:
    parts = out / "parts"
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if parts.is_dir() and sum(1 for p in parts.iterdir() if not
                                  p.name.startswith(".")) >= n:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError("no parts appeared")


def _sweep_cmd(study: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "cosim", "sweep", str(study), "--out", str(out), *extra]


@pytest.mark.slow
def test_a_killed_worker_is_replaced_and_the_sweep_completes(tmp_path, slow_reference):
    study, reference = slow_reference
    out = tmp_path / "out"
    proc = subprocess.Popen(_sweep_cmd(study, out, "--jobs", "2"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "CI": "1"})
    try:
        _wait_for_parts(out, 2, proc)
        workers = _workers(proc.pid)
        assert workers, "no pool workers found"
        os.kill(workers[0], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "ran 12: 12 ok, 0 failed; 1 pool restart;" in stdout
    assert "merged 12 runs" in stdout
    assert _deterministic(out) == reference


@pytest.mark.slow
def test_a_killed_sweep_resumes_with_the_same_results(tmp_path, slow_reference):
    study, reference = slow_reference
    out = tmp_path / "out"
    proc = subprocess.Popen(_sweep_cmd(study, out, "--jobs", "2", "--no-merge"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        _wait_for_parts(out, 3, proc)
        workers = _workers(proc.pid)
        assert workers
        os.kill(proc.pid, signal.SIGKILL)  # the runner dies mid-sweep, like a crash
        proc.wait()
        # its workers notice and exit instead of lingering
        t0 = time.monotonic()
        while any(_alive(w) for w in workers) and time.monotonic() - t0 < 10:
            time.sleep(0.1)
        assert not any(_alive(w) for w in workers)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
    done_before = sum(1 for p in (out / "parts").iterdir() if not p.name.startswith("."))
    assert 3 <= done_before < 12
    p = subprocess.run(_sweep_cmd(study, out, "--jobs", "2"), capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert f"{done_before} already done" in p.stdout and "merged 12 runs" in p.stdout
    assert not [e for e in (out / "parts").iterdir() if e.name.startswith(".tmp-")]
    assert _deterministic(out) == reference


def test_temporaries_of_dead_runners_are_removed(tmp_path, tiny_reference):
    study, _ = tiny_reference
    parts = tmp_path / "out" / "parts"
    parts.mkdir(parents=True)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = socket.gethostname()
    stale = parts / f".tmp-0123456789abcdef-{dead.pid}-abcd1234-{host}"
    live = parts / f".tmp-0123456789abcdef-{os.getpid()}-abcd1234-{host}"
    stale.mkdir()
    live.mkdir()
    run_study(study, tmp_path / "out", jobs=1, shard="0/8", progress=False)
    assert not stale.exists() and live.exists()


def test_a_run_that_raises_is_a_failure_row_and_can_be_retried(tmp_path):
    (tmp_path / "good.csv").write_text("time_s,speed_mps\n0,20\n5,22\n")
    study = Study.from_toml(_write(tmp_path, """\
[study]
name = "failing"
[base]
duration_s = 2.0
"controller.name" = "linear"
gp.enabled = false
leader.profile = "trace"
[axes]
"leader.trace_csv" = ["good.csv", "missing.csv"]
"""))
    out = tmp_path / "out"
    report = run_study(study, out, jobs=1, progress=False)
    assert (report.ok, report.failed, report.complete) == (1, 1, True)
    assert "missing.csv" in report.failures[0][1]
    merged = merge(out)
    runs = merged["runs"].set_index("leader.trace_csv")
    bad = runs.loc[str(tmp_path.resolve() / "missing.csv")]
    assert bad.status == "failed" and bad.error_type == "ConfigError"
    assert "missing.csv" in bad.error and bad.wall_time_s >= 0
    assert runs.loc[str(tmp_path.resolve() / "good.csv")].status == "ok"
    assert set(merged["metrics"]["run_id"]) == {runs.loc[str(tmp_path.resolve() /
                                                              "good.csv")].run_id}
    # a failure part counts as done on resume ...
    again = run_study(study, out, jobs=1, progress=False)
    assert (again.skipped, again.ok, again.failed) == (2, 0, 0)
    # ... and --retry-failed reruns it (here after the missing file appeared)
    (tmp_path / "missing.csv").write_text("time_s,speed_mps\n0,18\n")
    retry = run_study(study, out, jobs=1, progress=False, retry_failed=True)
    assert (retry.skipped, retry.ok, retry.failed) == (1, 1, 0)
    assert not list((out / "parts").glob("*.failed.json"))
    assert (merge(out)["runs"].status == "ok").all()


def test_failures_through_the_command_line_exit_0(tmp_path, capsys):
    topo = tmp_path / "loop.txt"
    topo.write_text("0 1\n1 1\n")  # a self-loop: valid config, invalid at build time
    path = _write(tmp_path, f"""\
[study]
name = "badtopo"
{FAST_BASE.format(duration=2.0)}
[axes]
"topology.name" = ["r_look_ahead", "{topo}"]
""")
    code = _main(["sweep", str(path), "--jobs", "1", "--out", str(tmp_path / "out")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "1 ok, 1 failed" in out and "self-loop" in out and "merged 2 runs" in out
    runs = pd.read_csv(tmp_path / "out" / "runs.csv")
    assert sorted(runs.status) == ["failed", "ok"]


# -- strict validation ------------------------------------------------------------------------


HEAD = '[study]\nname = "bad"\n'


@pytest.mark.parametrize("body, fragment", [
    (HEAD + '[axes]\n"platoon.wheels" = [4]\n', "unknown key 'platoon.wheels'"),
    (HEAD + '[axes]\n"channel.per" = []\n', "'channel.per' is empty"),
    (HEAD + "trails = 3\n", "unknown key 'study.trails'"),
    (HEAD + '[axis]\n"channel.per" = [0.1]\n', "unknown section [axis]"),
    (HEAD + '[[zip]]\n"channel.per" = [0.1, 0.2]\n"topology.r" = [1]\n', "equal lengths"),
    (HEAD + '[axes]\n"channel.per" = [0.1, 1.5]\n', "channel.per = 1.5"),
    (HEAD + '[base]\n"channel.pre" = 0.1\n', "unknown key 'channel.pre'"),
    (HEAD + '[axes]\n"channel.per" = 0.1\n', "must be a list"),
    (HEAD + '[axes]\ntrial = [0, 1]\n', "study.trials"),
    (HEAD + '[axes]\n"output.timeseries" = [true]\n', "study.outputs"),
    (HEAD + 'outputs = ["metrics", "video"]\n', "study.outputs"),
    (HEAD + '[zip]\n"channel.per" = [0.1]\n', "[[zip]]"),
    (HEAD + '[axes]\n"channel.per" = [0.1]\n[[zip]]\n"channel.per" = [0.2]\n',
     "already swept"),
    (HEAD + '[base]\n"channel.per" = 0.1\n[axes]\n"channel.per" = [0.2]\n', "one place"),
    (HEAD + '[axes]\n"channel.per" = [0.1, 0.1]\n', "same scenario"),
    (HEAD + '[axes]\n"platoon.n_vehicles" = [3, 10]\n"topology.r" = [5]\n', "topology.r"),
    ("[study]\ntrials = 2\n", "study.name"),
    (HEAD + "trials = 0\n", "study.trials"),
    (HEAD + 'scenario = "nope.toml"\n', "nope.toml"),
    (HEAD + "[axes\n", "not valid TOML"),
    (HEAD + '[axes]\nplatoon = [1]\n', "platoon is a section"),
    (HEAD + '[axes]\n"duration_s.x" = [1]\n', "'duration_s' is not a section"),
    (HEAD + '[base]\n"output.format" = "parquet"\n', "study.format"),
    (HEAD + 'format = "xlsx"\n', "study.format = 'xlsx'"),
    (HEAD + "format = 1\n", "study.format"),
])
def test_bad_study_files_exit_2_naming_the_problem(tmp_path, capsys, body, fragment):
    path = _write(tmp_path, body)
    out = tmp_path / "out"
    code = _main(["sweep", str(path), "--out", str(out)])
    _, err = capsys.readouterr()
    assert code == 2, err
    assert fragment in err and err.count("\n") == 1
    assert not out.exists()  # validated before anything ran


@pytest.mark.parametrize("args, fragment", [
    (["--shard", "2/2"], "--shard"), (["--shard", "a/b"], "--shard"),
    (["--jobs", "0"], "--jobs"), (["--dask", "tcp://x:1", "--jobs", "2"], "--jobs"),
])
def test_bad_options_exit_2(tmp_path, capsys, args, fragment):
    path = _write(tmp_path, TINY)
    code = _main(["sweep", str(path), "--out", str(tmp_path / "out"), *args])
    _, err = capsys.readouterr()
    assert code == 2 and fragment in err and err.count("\n") == 1


def test_python_dash_m_bad_study_exits_2_without_traceback(tmp_path):
    path = _write(tmp_path, HEAD + '[axes]\n"platoon.wheels" = [4]\n')
    p = subprocess.run([sys.executable, "-m", "cosim", "sweep", str(path)],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 2 and "platoon.wheels" in p.stderr
    assert "Traceback" not in p.stderr and p.stderr.count("\n") == 1


# -- merge, CLI odds and ends -----------------------------------------------------------------


def test_merge_timeseries_and_command_line(tmp_path, capsys):
    path = _write(tmp_path, TINY.replace('trials = 2\n', 'trials = 1\noutputs = '
                                         '["timeseries"]\n'))
    out = tmp_path / "out"
    assert _main(["sweep", str(path), "--out", str(out), "--jobs", "1", "--no-merge"]) == 0
    assert not (out / "runs.csv").exists()
    assert _main(["merge", str(out), "--timeseries"]) == 0
    msg = capsys.readouterr().out
    assert "4 runs (4 ok, 0 failed, 0 missing)" in msg
    ts = pd.read_csv(out / "timeseries.csv")
    assert list(ts.columns[:4]) == ["run_id", "channel.per", "topology.r", "trial"]
    assert len(ts) == 4 * 20 * 10 and ts.run_id.nunique() == 4
    manifest = (out / "manifest.json").read_text()
    assert '"runs": 4' in manifest and "merged_at" in manifest and "channel.per" in manifest
    assert _main(["merge", str(out), "--table", "packets"]) == 2
    assert "does not keep packets" in capsys.readouterr().err
    assert _main(["merge", str(tmp_path / "nothing")]) == 2


def test_incomplete_merge_exits_1(tmp_path, capsys, tiny_reference):
    study, _ = tiny_reference
    run_study(study, tmp_path / "out", jobs=1, shard="0/4", progress=False)
    assert _main(["merge", str(tmp_path / "out")]) == 1
    assert "--partial" in capsys.readouterr().err
    assert _main(["merge", str(tmp_path / "out"), "--partial"]) == 0
    assert "6 missing" in capsys.readouterr().out


def test_dry_run_lists_the_runs(tmp_path, capsys):
    path = _write(tmp_path, TINY)
    assert _main(["sweep", str(path), "--dry-run", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    table = pd.read_csv(io.StringIO(out), sep="\t")
    assert len(table) == 8 and list(table.columns) == ["run_id", "channel.per", "topology.r",
                                                       "trial"]
    assert not (tmp_path / "o").exists()


def test_progress_a_bar_on_request_plain_lines_otherwise(tmp_path, capsys, monkeypatch,
                                                        tiny_reference):
    study, _ = tiny_reference
    pytest.importorskip("tqdm")
    run_study(study, tmp_path / "a", jobs=1, shard="0/4", progress=True)
    err = capsys.readouterr().err
    assert "\r" in err and "2/2" in err and "failed 0" in err and "tiny" in err
    # stderr is not a terminal here: a start line with the run count, then plain lines, one
    # per run for 2 runs (5 % rounds up)
    run_study(study, tmp_path / "b", jobs=1, shard="0/4")
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(", elapsed")[0] for line in lines] == [
        "cosim sweep tiny: 2 runs to do", "cosim sweep tiny: 1/2 done, 0 failed",
        "cosim sweep tiny: 2/2 done, 0 failed"]
    assert all(", ETA " in line for line in lines[1:])
    # without tqdm a bar falls back to the same plain lines
    monkeypatch.setitem(sys.modules, "tqdm", None)
    run_study(study, tmp_path / "c", jobs=1, shard="0/4", progress="bar")
    err = capsys.readouterr().err
    assert "\r" not in err and err.count("\n") == 3 and "2/2 done" in err
    run_study(study, tmp_path / "d", jobs=1, shard="0/4", progress=False)
    assert capsys.readouterr().err == ""
    with pytest.raises(ConfigError, match="progress"):
        run_study(study, tmp_path / "e", progress="fancy")


def test_progress_lines_every_5_percent_or_60_s_with_a_fake_clock():
    from cosim.study.runner import LINE_EVERY_FRACTION, LINE_EVERY_S, _Lines

    assert (LINE_EVERY_FRACTION, LINE_EVERY_S) == (0.05, 60.0)
    now = [1000.0]
    stream = io.StringIO()
    lines = _Lines("fig7", 1260, stream, skipped=40, clock=lambda: now[0])

    def step(seconds: float, ok: int, failed: int = 0, restarts: int = 0, force=False):
        now[0] += seconds
        lines.update(ok, failed, restarts, force=force)

    step(30.0, 62)                 # below 63 runs (5 %) and 60 s: nothing
    step(1.0, 63)                  # 63 runs: a line
    step(59.0, 100)                # 59 s since the last line: nothing
    step(1.0, 100)                 # 60 s: a line although nothing finished since
    step(2.0, 125, failed=1)       # 126 runs done: the next 5 % step
    step(10.0, 126, failed=1, restarts=1)   # nothing (neither threshold)
    step(0.0, 126, failed=1, restarts=1, force=True)  # the end: a last line, as it changed
    step(0.0, 126, failed=1, restarts=1, force=True)  # unchanged: no repeat
    assert stream.getvalue().splitlines() == [
        "cosim sweep fig7: 1260 runs to do (40 done before)",  # at once, before any run
        "cosim sweep fig7: 63/1260 done, 0 failed, elapsed 31s, ETA 10m",
        "cosim sweep fig7: 100/1260 done, 0 failed, elapsed 1m31s, ETA 18m",
        "cosim sweep fig7: 126/1260 done, 1 failed, elapsed 1m33s, ETA 14m",
        "cosim sweep fig7: 127/1260 done, 1 failed, elapsed 1m43s, ETA 15m, 1 pool restart",
    ]


def test_out_that_is_a_file_exits_2_before_running(tmp_path, capsys):
    path = _write(tmp_path, TINY)
    afile = tmp_path / "taken"
    afile.write_text("not a folder\n")
    for out in (afile, afile / "sub"):
        code = _main(["sweep", str(path), "--jobs", "1", "--out", str(out)])
        _, err = capsys.readouterr()
        assert code == 2, err
        assert "--out" in err and str(out) in err and err.count("\n") == 1
    assert afile.read_text() == "not a folder\n"
    with pytest.raises(ConfigError, match="out_dir"):
        run_study(Study.from_toml(path), afile, jobs=1, progress=False)


def test_the_study_package_never_imports_the_command_line():
    code = ("import sys, cosim, cosim.study; assert cosim.Study is cosim.study.Study; "
            "print(sorted(m for m in sys.modules if m in ('cosim.cli', 'cosim.study')))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "['cosim.study']"


def test_study_in_python(tmp_path):
    base = Scenario(duration_s=2.0).with_overrides({"controller.name": "linear",
                                                    "gp.enabled": False})
    study = Study(name="py", base=base, axes=(("channel.per", (0.0, 0.2)),), trials=2)
    report = run_study(study, tmp_path, jobs=1, progress=False)
    assert report.ok == 4 and report.complete
    assert len(merge(tmp_path)["runs"]) == 4
    with pytest.raises(ConfigError, match="platoon.wheels"):
        Study(name="py", axes=(("platoon.wheels", (4,)),))


# -- submission order ---------------------------------------------------------------------------

MIXED = """\
[study]
name = "mixed"
trials = 2
[base]
gp.enabled = false
[axes]
duration_s = [1.0, 3.0]
[[zip]]
"controller.name" = ["linear", "smpc"]
"platoon.n_vehicles" = [4, 3]
"""


def test_runs_are_submitted_longest_first_by_estimate_or_recorded_times(tmp_path):
    from cosim.study.runner import estimated_cost, longest_first

    specs = sorted(Study.from_toml(_write(tmp_path, MIXED)).runs(), key=lambda s: s.run_id)
    order = longest_first(specs)
    costs = [estimated_cost(s) for s in order]
    assert costs == sorted(costs, reverse=True)
    # 3 s x 3 vehicles x 5 (SMPC) first, 1 s x 4 linear vehicles last
    assert costs[0] == 45.0 and costs[-1] == 4.0
    # ties keep the run-id order
    ties = [s.run_id for s in order if estimated_cost(s) == 45.0]
    assert ties == sorted(ties)
    # recorded times win; a run without one is scaled by the median recorded / estimate ratio
    cheap = [s for s in specs if estimated_cost(s) == 4.0]
    times = {s.run_id: estimated_cost(s) for s in specs}
    times[cheap[0].run_id] = 1000.0
    assert longest_first(specs, times)[0].run_id == cheap[0].run_id
    times = {s.run_id: 2.0 * estimated_cost(s) for s in specs[1:]}
    scaled = longest_first(specs, times)
    assert [estimated_cost(s) for s in scaled] == sorted(costs, reverse=True)


def test_order_from_a_runs_table_same_results_and_bad_tables_exit_2(tmp_path, capsys,
                                                                     tiny_reference):
    study, expected = tiny_reference
    path = _write(tmp_path, TINY)
    runs = tmp_path / "old_runs.csv"
    ids = sorted(s.run_id for s in study.runs())
    pd.DataFrame({"run_id": ids, "wall_time_s": range(len(ids))}).to_csv(runs, index=False)
    out = tmp_path / "out"
    assert _main(["sweep", str(path), "--out", str(out), "--jobs", "1", "--no-progress",
                  "--order-from", str(runs)]) == 0
    assert _deterministic(out) == expected
    capsys.readouterr()
    bad = tmp_path / "bad.csv"
    bad.write_text("run_id,seconds\nabc,1\n")
    code = _main(["sweep", str(path), "--out", str(tmp_path / "o2"), "--order-from", str(bad)])
    _, err = capsys.readouterr()
    assert code == 2 and "wall_time_s" in err and err.count("\n") == 1
    code = _main(["sweep", str(path), "--out", str(tmp_path / "o3"),
                  "--order-from", str(tmp_path / "none.csv")])
    _, err = capsys.readouterr()
    assert code == 2 and "none.csv" in err
    bad.write_text("run_id,wall_time_s\nabc,slow\n")
    code = _main(["sweep", str(path), "--out", str(tmp_path / "o4"), "--order-from", str(bad)])
    _, err = capsys.readouterr()
    assert code == 2 and "holds no number" in err and err.count("\n") == 1


def test_the_study_benchmark_schedules_recorded_runs_and_names_bad_parts(tmp_path):
    """``cosim bench study``'s schedule row: list scheduling on recorded times (no run)."""
    from cosim.bench.study import makespan, report_markdown, run_benchmark

    assert makespan([3.0, 3.0, 2.0, 2.0, 2.0], 2) == 7.0   # run-id order: 3+2+2 / 3+2
    assert makespan([3.0, 3.0, 2.0, 2.0, 2.0], 1) == 12.0
    runs = tmp_path / "out" / "runs.csv"
    runs.parent.mkdir()
    pd.DataFrame({"run_id": ["a", "b", "c", "d"], "wall_time_s": [1.0, 1.0, 1.0, 3.0]}).to_csv(
        runs, index=False)
    res = run_benchmark(parts="", schedule=str(runs), jobs=2)
    sc = res["schedule"]
    assert (sc["run_id_order_s"], sc["longest_first_s"], sc["lower_bound_s"]) == (4.0, 3.0, 3.0)
    md = report_markdown(res)
    assert "out/runs.csv" in md and "| longest first | 0.05 | +0.0% |" in md
    with pytest.raises(ValueError, match="nope"):
        run_benchmark(parts="nope")


def test_the_component_benchmark_times_every_part_and_removes_its_wrappers():
    """``-o parts=components``: calls counted per named part of one (short) run; the library's
    functions are the original ones afterwards (no timing asserted)."""
    from cosim.bench.study import COMPONENTS, component_target, report_markdown, run_benchmark

    def current():
        return [getattr(*component_target(module, path)) for _, module, path, _ in COMPONENTS]

    before = current()
    res = run_benchmark(parts="components", set="duration_s=2.0")
    assert current() == before
    rows = {r["part"]: r for r in res["components"]["rows"]}
    assert rows["SMPC tick"]["calls"] == 9 * 20  # 9 followers x 20 ticks
    assert rows["engine: every vehicle's control tick"]["calls"] == 10 * 20
    assert rows["GP fits"]["calls"] == 20 and rows["leader MPC"]["calls"] == 20
    assert rows["branch-and-bound"]["total_s"] <= rows["SMPC tick"]["total_s"]
    assert "| · · branch-and-bound |" in report_markdown(res)
    # the compiled solvers' calls are timed through proxies, and the classes restored after
    import daqp
    import piqp

    from cosim.bench.study import SOLVER_CLASSES
    assert all(isinstance(getattr({"daqp": daqp, "piqp": piqp}[m], n), type)
               for m, n in SOLVER_CLASSES)
    c = res["components"]
    # at least a setup and a solve per DAQP node solve, and the leader's 20 PIQP solves
    assert c["solver_calls"] >= 2 * rows["DAQP node solves (bounds update + solve)"]["calls"] + 20
    assert 0.0 < c["solver_s"] < c["wall_s"]
    assert "inside the compiled QP solvers' calls" in report_markdown(res)


# -- replicas of seed-independent runs ----------------------------------------------------------

DETERMINISTIC = """\
[study]
name = "det"
trials = 3
outputs = ["metrics", "timeseries", "packets"]
""" + FAST_BASE.format(duration=2.0) + """\
"sensor.model" = "perfect"
[axes]
"channel.per" = [0.0, 0.2]
"topology.r" = [1, 2]
"""


def test_seed_independent_runs_are_replicated_bit_identically(tmp_path, capsys):
    """PER 0 with an exact sensor draws nothing: one run per cell, the other trials replicas;
    the merged tables equal those of running everything, resuming replicates too."""
    path = _write(tmp_path, DETERMINISTIC)
    study = Study.from_toml(path)
    full = run_study(study, tmp_path / "full", jobs=1, progress=False, replicas=False)
    assert (full.ok, full.replicated) == (12, 0)
    # with 2 workers too: a run waits while its group's first run is in flight
    rep = run_study(study, tmp_path / "rep", jobs=2, progress=False)
    # PER 0: 2 cells x (3 trials - 1) replicas; PER 0.2 draws its losses: no replica
    assert (rep.ok, rep.replicated, rep.complete) == (12, 4, True)
    for out in ("full", "rep"):
        merge(tmp_path / out, timeseries=True, tables=["packets"])
    assert _deterministic(tmp_path / "rep") == _deterministic(tmp_path / "full")
    for table in ("timeseries.csv", "packets.csv"):
        assert (tmp_path / "rep" / table).read_bytes() == (tmp_path / "full" / table).read_bytes()
    runs = pd.read_csv(tmp_path / "rep" / "runs.csv")
    assert (runs.wall_time_s == 0).sum() == 4
    assert set(runs[runs.wall_time_s == 0]["channel.per"]) == {0.0}
    import json
    for d in (tmp_path / "rep" / "parts").iterdir():
        info = json.loads((d / "run.json").read_text())
        man = info["manifest"]
        assert man["trial"] == info["trial"] and man["config"]["trial"] == info["trial"]
        assert man["seed_independent"] == (man["config"]["channel"]["per"] == 0.0)
        if "replica_of" in man:
            assert info["wall_time_s"] == 0.0 and man["replica_of"] != info["run_id"]
    # a resumed sweep replicates from a finished part of an earlier call
    parts = tmp_path / "rep" / "parts"
    replicas = [d for d in parts.iterdir()
                if "replica_of" in json.loads((d / "run.json").read_text())["manifest"]]
    import shutil
    for d in replicas[:2]:
        shutil.rmtree(d)
    capsys.readouterr()
    again = run_study(study, tmp_path / "rep", jobs=1, progress="lines")
    assert (again.skipped, again.ok, again.replicated) == (10, 2, 2)
    import re
    counts = [(int(a), int(b)) for a, b in re.findall(r"(\d+)/(\d+) done",
                                                      capsys.readouterr().err)]
    assert counts and all(a <= b for a, b in counts) and counts[-1][0] == counts[-1][1]
    merge(tmp_path / "rep")
    assert _deterministic(tmp_path / "rep") == _deterministic(tmp_path / "full")
    # the command line: --no-replicas runs everything
    out = tmp_path / "cli"
    assert _main(["sweep", str(path), "--out", str(out), "--jobs", "1", "--no-progress",
                  "--no-replicas"]) == 0
    assert "replicas" not in capsys.readouterr().out
    assert _main(["sweep", str(path), "--out", str(tmp_path / "cli2"), "--jobs", "1",
                  "--no-progress"]) == 0
    assert "4 of them replicas of seed-independent runs" in capsys.readouterr().out


def test_seed_independence_is_what_the_streams_say():
    """A run is seed-independent exactly when none of its keyed streams drew: ideal links and
    an exact sensor; any loss, sensor noise, random latency or beacon phase draws."""
    from cosim.simulate import run

    base = {"duration_s": 2.0, "controller.name": "linear", "gp.enabled": False,
            "topology.r": 2, "sensor.gap_noise_std_m": 0.0,
            "sensor.range_rate_noise_std_mps": 0.0, "sensor.dropout_prob": 0.0}
    cases = [({}, True), ({"channel.per": 0.1}, False),
             ({"sensor.gap_noise_std_m": 0.05}, False), ({"sensor.dropout_prob": 0.1}, False),
             ({"timing.beacon_phase": "random"}, False),
             ({"channel.latency_model": "exponential"}, False)]
    from cosim.study.runner import certainly_draws
    from cosim.study.spec import RunSpec

    for extra, expected in cases:
        sc = Scenario().with_overrides({**base, **extra})
        r = run(sc)
        assert r.manifest()["seed_independent"] is expected, extra
        # the runner's static test never calls a seed-independent run certain to draw
        spec = RunSpec(run_id="x", overrides={}, trial=0, scenario=sc)
        assert certainly_draws(spec) is not expected, extra
    # and a seed-independent run is the same for another seed and trial
    a = run(Scenario().with_overrides(base))
    b = run(Scenario().with_overrides({**base, "seed": 99, "trial": 7}))
    assert a.metrics.equals(b.metrics)
    assert a.tables()["timeseries"].equals(b.tables()["timeseries"])


def test_only_the_assembly_creates_keyed_streams():
    """The proof behind replicas: the seed and trial reach a run only through the keyed
    streams the assembly makes (no other module of the simulation makes a generator, uses the
    stdlib's random, or reads a scenario's seed or trial)."""
    import re

    root = Path(__file__).resolve().parents[1] / "cosim"
    makers, readers = set(), set()
    for f in root.rglob("*.py"):
        rel = f.relative_to(root).as_posix()
        if rel.startswith("bench/") or rel == "rng.py":
            continue
        text = f.read_text()
        if re.search(r"rng\.stream\(|default_rng\(|np\.random\.\w+\(|PCG64|SeedSequence|"
                     r"^\s*(import random|from random import)", text, re.M):
            makers.add(rel)
        if re.search(r"\b(sc|scenario|self\.sc|spec\.scenario|run_sc)\.(seed|trial)\b", text):
            readers.add(rel)
    assert makers == {"assembly.py"}
    # besides the assembly's streams: the manifest, the command line's printout, run ids
    assert readers <= {"assembly.py", "results.py", "cli.py", "study/spec.py", "study/store.py"}
    assert "assembly.py" in readers
