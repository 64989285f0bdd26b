"""The documentation's examples work: every Python block runs, every shell example names
files, studies and keys that exist.

Python blocks of README.md and docs/*.md run in a scratch folder (with the repository's
``studies/`` linked in, so relative paths resolve), with short durations: scenarios run for
at most 2 s and a study runs only its first two runs. A block whose first line is a comment
starting with ``# excerpt`` shows an edit of a source file (e.g. a new registry entry): it is
compiled (syntax-checked), not run.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from cosim.config import ConfigError, Scenario, parse_override

REPO = Path(__file__).resolve().parent.parent
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")),
        *sorted((REPO / "studies").glob("*/README.md")), REPO / "studies" / "README.md"]
SHORT_S = 2.0
PLACEHOLDERS = {"my_scenario.toml", "my.toml"}
"""File names the examples use for the reader's own files."""


def _blocks(path: Path, langs: tuple[str, ...]) -> list[str]:
    return [body for lang, body in re.findall(r"```(\w*)\n(.*?)```", path.read_text(), re.S)
            if lang in langs]


PY_BLOCKS = [(p, b) for p in DOCS if p.exists() for b in _blocks(p, ("python", "py"))]


@pytest.fixture
def short_runs(monkeypatch):
    import cosim.simulate
    import cosim.study.spec

    real_run = cosim.simulate.run

    def short(scenario=None, **kw):
        sc = scenario if scenario is not None else Scenario()
        return real_run(sc.with_overrides({"duration_s": min(sc.duration_s, SHORT_S)}), **kw)

    monkeypatch.setattr(cosim.simulate, "run", short)
    monkeypatch.setattr(cosim, "run", short)
    real_runs = cosim.study.spec.Study.runs

    def first_two(self):
        import dataclasses

        return [dataclasses.replace(s, scenario=s.scenario.with_overrides(
            {"duration_s": SHORT_S})) for s in real_runs(self)[:2]]

    monkeypatch.setattr(cosim.study.spec.Study, "runs", first_two)


@pytest.mark.parametrize("path, code", PY_BLOCKS,
                         ids=[f"{p.relative_to(REPO)}-{i}" for i, (p, _) in
                              enumerate(PY_BLOCKS)])
def test_python_blocks_run(path, code, tmp_path, monkeypatch, short_runs):
    compiled = compile(code, str(path), "exec")
    if code.lstrip().startswith("# excerpt"):
        return
    (tmp_path / "studies").symlink_to(REPO / "studies")
    monkeypatch.chdir(tmp_path)
    exec(compiled, {"__name__": "__doc_example__"})


def _commands() -> list[tuple[Path, list[str]]]:
    out = []
    for path in DOCS:
        if not path.exists():
            continue
        for block in _blocks(path, ("sh", "bash", "shell", "")):
            for line in block.replace("\\\n", " ").splitlines():
                for part in re.split(r"&&|\|", line.split("  #")[0]):
                    try:
                        words = shlex.split(part, comments=True)
                    except ValueError:
                        continue
                    words = [w.removeprefix(".venv/bin/") for w in words]
                    if words[:3] == ["python", "-m", "cosim"]:
                        words = ["cosim", *words[3:]]
                    if words and words[0] in ("cosim", "python"):
                        out.append((path, words))
    return out


COMMANDS = _commands()


def _is_placeholder(word: str) -> bool:
    return (word in PLACEHOLDERS or word.isupper() or "$" in word or word.startswith("[")
            or "..." in word or word.split(".")[0].isupper() or word.startswith(("out/", "/tmp")))


@pytest.mark.parametrize("path, words", COMMANDS,
                         ids=[f"{p.relative_to(REPO)}:{' '.join(w)[:60]}" for p, w in COMMANDS])
def test_shell_examples_name_what_exists(path, words):
    if words[0] == "python":
        for w in words[1:]:
            if w.endswith(".py") and not _is_placeholder(w):
                assert (REPO / w).is_file(), f"{path.name}: {w} does not exist"
        return
    if len(words) < 2 or words[1].startswith("-") or words[1].endswith(":"):
        return  # `cosim --version`, or a printed progress line
    from cosim.cli import _parser

    sub = words[1]
    choices = _parser()._subparsers._group_actions[0].choices
    assert sub in choices, f"{path.name}: no command `cosim {sub}`"
    sets = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
    for text in sets:
        if _is_placeholder(text):
            continue
        key, value = parse_override(text)
        try:
            Scenario().with_overrides({key: value})
        except ConfigError as exc:
            pytest.fail(f"{path.name}: `--set {text}`: {exc}")
    for w in words[2:]:
        w = w.partition("=")[2] if "=" in w else w  # `-o schedule=out/x/runs.csv`: the value
        if w.endswith((".toml", ".csv", ".py")) and not _is_placeholder(w):
            assert (REPO / w).is_file(), f"{path.name}: {w} does not exist"
        elif w.startswith(("studies/", "topologies/", "docs/")):
            assert (REPO / w).exists(), f"{path.name}: {w} does not exist"
