"""One writer per data folder: the lock's own rules, then real stage processes on one folder."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import copy_chain, make

from pipeline.infra.lock import LOCK_NAME, FolderInUse, holder, writing

_HOLD = (
    "import sys, time\n"
    "from pathlib import Path\n"
    "from pipeline.infra.lock import writing\n"
    "with writing(Path(sys.argv[1]), 'ccwnet'):\n"
    "    print('held', flush=True)\n"
    "    time.sleep(600)\n"
)


def _wait_until(condition, seconds: float = 120.0) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_the_lock_is_exclusive_names_its_holder_and_dies_with_it(tmp_path):
    data = tmp_path / "data" / "smoke"
    assert holder(data) is None  # no folder yet: nobody holds it, and nothing is made
    assert not data.exists()
    with writing(data, "ccwnet"):
        held = holder(data)
        assert (held.what, held.pid) == ("ccwnet", os.getpid()) and held.since.endswith("+00:00")
        with pytest.raises(FolderInUse) as refused, writing(data, "labels"):
            pass
        line = str(refused.value)
        assert line.startswith(f"{data} is in use by ccwnet (PID {os.getpid()}, since 20")
        assert "\n" not in line and "nothing was started or changed" in line
    assert holder(data) is None and (data / LOCK_NAME).read_text() == ""
    # Another process's lock, and that process killed: the folder is free at once.
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(data)], stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline() == b"held\n"
        assert holder(data).pid == proc.pid
        refused = pytest.raises(FolderInUse, match=rf"in use by ccwnet \(PID {proc.pid}, since")
        with refused, writing(data, "labels"):
            pass
    finally:
        proc.kill()
        proc.wait()
    assert holder(data) is None
    with writing(data, "labels"):
        assert holder(data).what == "labels"


def _stage(copy: Path, stage: str) -> list[str]:
    return [sys.executable, "-m", "pipeline.stages", stage, "--profile", "smoke"]


@pytest.mark.slow
def test_a_second_run_on_a_folder_in_use_is_refused_and_the_first_ones_outputs_are_whole(
    project, tmp_path, capsys
):
    """A `ccwnet` stopped (SIGSTOP) while it holds the lock: a second `ccwnet`, `make ccwnet`,
    `make verify` and `make clean` are refused in one line naming it; `make list` shows it;
    resumed, it finishes with every file it must leave."""
    from ccwnet.files import load_model
    from pipeline.infra.artifacts import read_table
    from pipeline.reporting import verify
    from pipeline.reporting.listing import listing
    from pipeline.tables.ccwnet import RUNS_SCHEMA

    copy = copy_chain(project, tmp_path)
    data = copy / "data" / "smoke"
    first = subprocess.Popen(
        _stage(copy, "ccwnet"), cwd=copy, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        _wait_until(lambda: getattr(holder(data), "pid", None) == first.pid)
        os.kill(first.pid, signal.SIGSTOP)
        second = subprocess.run(_stage(copy, "ccwnet"), cwd=copy, capture_output=True, text=True)
        named = f"data/smoke is in use by ccwnet (PID {first.pid}, since 20"
        assert second.returncode == 1 and second.stderr.count("\n") == 1, second.stderr
        assert second.stderr.startswith(f"ccwnet: error: {named}"), second.stderr
        through_make = make(copy, "ccwnet")
        lines = through_make.stderr.strip().splitlines()
        assert through_make.returncode != 0 and len(lines) == 1 and named in lines[0], lines
        assert "pipeline.stages" not in through_make.stdout  # refused before Make planned
        with pytest.raises(SystemExit, match=r"verify: error: .* is in use by ccwnet"):
            verify.main(["--profile", "smoke", "--data", str(data)])
        assert f"  in use by ccwnet (PID {first.pid}, since" in listing(copy / "data")
        cleaned = make(copy, "clean")
        assert cleaned.returncode != 0 and f"make clean: error: {named}" in cleaned.stderr
        assert (data / "rollouts.parquet").is_file()
    finally:
        os.kill(first.pid, signal.SIGCONT)
    assert first.wait(timeout=300) == 0, first.stderr.read().decode()[-2000:]
    assert holder(data) is None
    capsys.readouterr()
    verify.main(["--profile", "smoke", "--data", str(data)])  # exits only on a problem
    assert "verify: ccwnet: 28 files as recorded" in capsys.readouterr().out
    runs = read_table(data / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    assert len(runs) == 6
    for path in runs["path"]:  # every model the first run trained, as evaluate loads them
        model, _ = load_model(data / path / "model.pt")
        assert model.spec.names


@pytest.mark.slow
def test_a_killed_lock_holder_leaves_the_folder_to_the_next_run(project, tmp_path, in_process):
    copy = copy_chain(project, tmp_path)
    data = copy / "data" / "smoke"
    first = subprocess.Popen(_stage(copy, "ccwnet"), cwd=copy, stderr=subprocess.DEVNULL)
    _wait_until(lambda: getattr(holder(data), "pid", None) == first.pid)
    _wait_until(lambda: any(data.glob(".ccwnet.*.staging/warmup")))  # it is writing
    first.kill()
    first.wait()
    assert holder(data) is None
    again = in_process("ccwnet", "--profile", "smoke", cwd=copy)
    assert again.returncode == 0, again.stderr[-2000:]
    assert not list(data.glob(".ccwnet.*")), "the dead run's staging folder is cleared"
