"""Shared fixtures: one smoke-profile chain (`make all PROFILE=smoke`) in a copy of the project."""

import shutil
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest
import torch

# One thread: the suite's models are tiny, and on a machine busy with other work (CI may run
# the suite beside it) torch's worker threads spin against it, ~7x slower (measured).
torch.set_num_threads(1)

ROOT = Path(__file__).parents[1]
VENV = Path(sys.prefix)
_SKIP = {".git", ".venv", "__pycache__", ".pytest_cache", ".ruff_cache"}


def wall_clock_aside(frame):
    """A table without its wall-clock columns (`seconds`, `seconds_<part>`): what two runs of
    the same work may differ in."""
    return frame.drop(
        columns=[c for c in frame.columns if c == "seconds" or c.startswith("seconds_")]
    )


def copy_project(dest: Path) -> Path:
    """The project's sources (no venv, no artifacts) copied to dest, file times kept."""

    def ignore(folder, names):
        skip = {n for n in names if n in _SKIP or n.endswith(".egg-info")}
        if Path(folder).resolve() == (ROOT / "data").resolve():
            skip |= {n for n in names if n != "README.md"}
        return skip

    shutil.copytree(ROOT, dest, ignore=ignore)
    return dest


def copy_chain(project: Path, dest: Path) -> Path:
    """A copy of the project with the chain's smoke data (file times kept: Make sees it up to
    date), for a test that changes them: the shared chain is read by tests on both workers."""
    copy = copy_project(dest / "ccw")
    shutil.copytree(project / "data" / "smoke", copy / "data" / "smoke")
    return copy


def make(project: Path, *args: str) -> subprocess.CompletedProcess:
    """make in the copy, with this interpreter's venv taken as built (never reinstalled)."""
    cmd = [
        "make",
        "-C",
        str(project),
        f"VENV={VENV}",
        "-o",
        f"{VENV}/.installed",
        "PROFILE=smoke",
        *args,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=900)


def rerecord(data: Path, file: Path) -> None:
    """Make the record of the stage that wrote `file` agree with its bytes now (or with its
    absence): a corruption that gets past the record's hash check to the reader's own."""
    import json

    from pipeline.infra.graph import STAGES
    from pipeline.infra.provenance import digest

    rel = str(file.relative_to(data))
    stage = next(s for s in STAGES.values() if rel in s.outputs or rel.split("/")[0] in s.outputs)
    record = data / stage.record
    content = json.loads(record.read_text())
    if file.exists():
        content["outputs"][rel] = digest(file)
    else:
        content["outputs"].pop(rel)
    record.write_text(json.dumps(content))


class Ran(NamedTuple):
    """What a stage run in this process left: its exit status and what it wrote to stderr."""

    returncode: int
    stderr: str


@pytest.fixture
def in_process(monkeypatch, capsys):
    """Run a stage's main([...]) in this process, in a folder (as `python -m pipeline.stages`
    would there): its exit status and stderr, without paying a new interpreter's imports."""

    def run(stage: str, *args: str, cwd: Path) -> Ran:
        import importlib
        import signal

        module = importlib.import_module(f"pipeline.stages.{stage}")
        handler = signal.getsignal(signal.SIGTERM)
        capsys.readouterr()
        with monkeypatch.context() as m:
            m.chdir(cwd)
            try:
                module.main(list(args))
                code = 0
            except SystemExit as done:
                if isinstance(done.code, str):  # what the interpreter prints, with status 1
                    print(done.code, file=sys.stderr)
                    code = 1
                else:
                    code = done.code or 0
            finally:
                signal.signal(signal.SIGTERM, handler)
        return Ran(code, capsys.readouterr().err)

    return run


def _build_chain(copy: Path) -> None:
    copy_project(copy)
    done = make(copy, "all")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    (copy / "make_all.log").write_text(done.stdout)
    (copy / "make_all.err").write_text(done.stderr)


@pytest.fixture(scope="session")
def project(tmp_path_factory, worker_id) -> Path:
    """A copy of the project in which `make all PROFILE=smoke` has run: built once per test
    session, by the first worker that asks (pytest-xdist), and read by every worker."""
    if worker_id == "master":  # not under xdist
        copy = tmp_path_factory.mktemp("project") / "ccw"
        _build_chain(copy)
        return copy
    from filelock import FileLock

    shared = tmp_path_factory.getbasetemp().parent
    copy, done = shared / "chain" / "ccw", shared / "chain" / "built"
    with FileLock(str(shared / "chain.lock")):
        if not done.exists():
            _build_chain(copy)
            done.touch()
    return copy


@pytest.fixture(scope="session")
def smoke(project) -> Path:
    return project / "data" / "smoke"


CHAIN_AT_THE_END = ("test_make_all_with_set_recovers_from_kills_in_a_folder_of_its_own",)
"""Tests that read the chain only at their end (`request.getfixturevalue`): run first, beside
the chain's build."""


def _uses_the_chain(item: pytest.Item) -> bool:
    named = getattr(item, "originalname", item.name) in CHAIN_AT_THE_END
    return named or "project" in getattr(item, "fixturenames", ())


LONGEST = (
    "test_the_command_a_corrupt_input_names_repairs_it",
    "test_the_docs_smoke_example_runs_and_a_second_request_keeps_the_firsts_what_ifs",
    "test_make_all_catches_a_file_changed_after_its_stage_and_the_named_command_repairs_it",
)
"""The chain's tests that run a stage or more: first once the chain is built, so that the two
workers do not end on them one after the other (a scheduling hint, never a result)."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Each test that needs the chain marked `chain`; the one that builds the chain first and
    the one that runs a chain of its own beside it at the middle (one per worker), every test
    that needs no chain before the chain's other tests, the longest of those first."""
    chained = [i for i in items if _uses_the_chain(i)]
    for item in chained:
        item.add_marker(pytest.mark.chain)
    free = [i for i in items if not _uses_the_chain(i)]
    name = lambda i: getattr(i, "originalname", i.name)  # noqa: E731
    beside = [i for i in chained if name(i) in CHAIN_AT_THE_END]
    builds = [i for i in chained if i not in beside][:1]
    rank = {n: k for k, n in enumerate(LONGEST)}
    later = sorted(
        (i for i in chained if i not in beside and i not in builds),
        key=lambda i: rank.get(name(i), len(rank)),
    )
    rest = free + later
    # pytest-xdist's worksteal hands the first half to one worker, the second to the other:
    # the chain's build heads the first, the test that runs a chain of its own the second.
    half = (len(rest) + len(builds) + len(beside)) // 2 - len(builds)
    items[:] = builds + rest[:half] + beside + rest[half:]
