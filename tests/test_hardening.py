"""Nothing lost, nothing stale, nothing silently wrong: bad command lines, corrupt or foreign
inputs, interrupts and kills, each on a copy of the smoke chain."""

import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import VENV, copy_chain, copy_project, make, rerecord

from pipeline.infra.graph import STAGES
from pipeline.infra.lock import LOCK_NAME
from pipeline.infra.provenance import check_upstream, digest, read_profile
from pipeline.profiles import get_profile
from pipeline.reporting.reproduction import digests
from pipeline.tables.layout import declared

pytestmark = pytest.mark.slow
SMOKE = get_profile("smoke")
ROOT = Path(__file__).parents[1]
_DEFAULT_SIGINT = {"preexec_fn": lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)}


_copy = copy_chain


def _data_files(data: Path) -> list[Path]:
    """The files of a data folder, its lock aside (every writer, refused or not, rewrites who
    holds it: docs/architecture.md)."""
    return [p for p in sorted(data.rglob("*")) if p.is_file() and p.name != LOCK_NAME]


def _dot_files(data: Path) -> list[Path]:
    """What interrupted writes leave: temporary files and staging folders (the lock aside)."""
    return [p for p in data.rglob(".*") if p.name != LOCK_NAME]


def _files(data: Path) -> dict[str, bytes]:
    return {str(p.relative_to(data)): p.read_bytes() for p in _data_files(data)}


def _error_line(done: subprocess.CompletedProcess) -> str:
    lines = [x for x in done.stderr.splitlines() if not x.startswith(("make:", "make["))]
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    return lines[-1]


# ------------------------------------------------------------- PROFILE
@pytest.fixture(scope="module")
def untouched(project, tmp_path_factory) -> Path:
    """One copy for the tests that must change nothing."""
    return _copy(project, tmp_path_factory.mktemp("untouched"))


@pytest.mark.parametrize(
    "profile", ["", " ", "smoke ", os.path.join("..", ".."), "nope", "smoke default"]
)
@pytest.mark.parametrize("target", ["clean", "all", "labels", "test", "help"])
def test_a_bad_profile_is_refused_before_anything_runs(untouched, profile, target):
    copy = untouched
    before = _files(copy / "data")
    done = subprocess.run(
        ["make", "-C", str(copy), f"VENV={VENV}", f"PROFILE={profile}", target],
        capture_output=True,
        text=True,
    )
    assert done.returncode != 0
    errors = [x for x in done.stderr.splitlines() if "***" in x]
    assert len(errors) == 1 and "use one of: smoke default paper" in errors[0]
    assert _files(copy / "data") == before and (copy / "data" / "README.md").is_file()


def test_clean_deletes_only_its_profiles_folder(project, tmp_path):
    copy = _copy(project, tmp_path)
    (copy / "data" / "default").mkdir()
    (copy / "data" / "default" / "keep.txt").write_text("keep")
    assert "rm -rf -- data/smoke/\n" in make(copy, "-n", "clean").stdout
    assert make(copy, "clean").returncode == 0
    assert sorted(p.name for p in (copy / "data").iterdir()) == ["README.md", "default"]


# ---------------------------------------------------------- provenance
def test_make_reruns_exactly_the_stages_whose_settings_changed(project, tmp_path):
    copy = _copy(project, tmp_path)
    config = copy / "pipeline" / "profiles.py"
    original = config.read_text()

    def planned() -> list[str]:
        plan = make(copy, "-n", "data/smoke/report/REPORT.md").stdout
        return re.findall(r"-m pipeline\.stages (\w+) ", plan)

    assert planned() == []
    config.write_text(original.replace("samples=1_000", "samples=1_100", 1))
    assert planned() == ["rollouts", "labels", "donors", "ccwnet", "evaluate", "report"]
    config.write_text(original)  # undone: nothing to redo
    assert planned() == []
    smoke = 'Profile(\n        name="smoke",'
    edited = original.replace(smoke, smoke + "\n        report=ReportConfig(alpha=0.1),", 1)
    imports = "from pipeline.overrides import"
    config.write_text(
        edited.replace(imports, f"from pipeline.config import ReportConfig\n{imports}", 1)
    )
    assert planned() == ["report"]
    config.write_text(original)
    assert planned() == []
    stage = copy / "pipeline" / "stages" / "evaluate.py"
    stage.write_text(stage.read_text() + "\n# a comment is not code\n")
    assert planned() == []
    stage.write_text(stage.read_text() + "\nTWEAK = 1\n")
    assert planned() == ["evaluate", "report"]


# ------------------------------------------------------- corrupt inputs
@pytest.mark.parametrize(
    ("file", "reader", "maker"),
    [
        ("labels.parquet", "donors", "labels"),
        ("donors/donors.parquet", "ccwnet", "donors"),
        ("rollouts.parquet", "labels", "rollouts"),
        ("ccwnet/runs.parquet", "evaluate", "ccwnet"),
        ("eval/metrics.parquet", "report", "evaluate"),
        ("expert/policy.zip", "rollouts", "expert"),
    ],
)
def test_the_command_a_corrupt_input_names_repairs_it(
    project, tmp_path, in_process, file, reader, maker
):
    """The labels' case through Make, its reader and the command it names, exactly; the other
    stages' run in this process, as Make runs them (the same stage, the same message)."""
    copy = _copy(project, tmp_path)
    data = copy / "data" / "smoke"
    path = data / file
    path.write_bytes(np.random.default_rng(0).bytes(path.stat().st_size))
    through_make = maker == "labels"
    done = make(copy, reader) if through_make else _stage(in_process, copy, reader)
    assert done.returncode != 0
    line = _error_line(done)
    assert line.startswith(f"{reader}: error: data/smoke/{file}")
    command = re.search(r"\(remake it: (make [^)]+)\)$", line).group(1)
    assert command == f"make {maker} PROFILE=smoke"
    if through_make:
        repaired = make(copy, *command.split()[1:])  # exactly what the message says
        assert repaired.returncode == 0, repaired.stderr[-2000:]
        assert f"pipeline.stages {maker} " in repaired.stdout
    else:
        repaired = _stage(in_process, copy, maker)
        assert repaired.returncode == 0, repaired.stderr[-2000:]
    # The stage rerun on the same inputs: every table and model of the chain (wall-clock
    # columns and a zip's write times aside) is the clean run's, its own outputs included.
    assert digests(data) == digests(project / "data" / "smoke")
    if maker == "evaluate":  # and its record is the repaired folder's
        assert make(copy, "verify").returncode == 0


def test_make_all_catches_a_file_changed_after_its_stage_and_the_named_command_repairs_it(
    project, tmp_path
):
    copy = _copy(project, tmp_path)
    data = copy / "data" / "smoke"
    path = data / "eval" / "flights.parquet"
    times = path.stat()
    path.write_bytes(path.read_bytes()[: times.st_size // 2])  # truncated, its time kept
    os.utime(path, ns=(times.st_atime_ns, times.st_mtime_ns))
    done = make(copy, "all")
    assert done.returncode != 0 and "pipeline.stages" not in done.stdout, "nothing reran"
    line = _error_line(done)
    assert line == (
        "verify: error: data/smoke/eval/flights.parquet: is not the file evaluate wrote "
        "(its SHA-256 differs from data/smoke/eval/config.json) "
        "(remake it: make evaluate PROFILE=smoke)"
    ), line
    listed = make(copy, "verify")
    assert listed.returncode != 0 and "verify: expert: 3 files as recorded" in listed.stdout
    others = len(declared(SMOKE, "evaluate").required) - 1
    assert f"verify: evaluate: {others} files as recorded, 1 problem" in listed.stdout
    # `make evaluate` repairing the eval folder is the corrupt-input matrix's evaluate case.


def _stage(in_process, copy: Path, stage: str, *extra: str):
    """The stage on the smoke profile in the copy, run in this process (conftest.in_process)."""
    return in_process(stage, "--profile", "smoke", *extra, cwd=copy)


def _frame_edit(path: Path, edit) -> None:
    df = pd.read_parquet(path)
    edited = edit(df)
    (df if edited is None else edited).to_parquet(path)


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("twenty", "env.episode_s = 'twenty': must be a finite number"),
        (-5.0, "env.episode_s = -5.0: must be > 0 s"),
    ],
)
def test_a_bad_setting_in_a_stages_record_is_one_line_and_changes_nothing(
    project, tmp_path, value, words, in_process
):
    import json

    copy = _copy(project, tmp_path)
    data = copy / "data" / "smoke"
    record = data / "expert" / "config.json"
    content = json.loads(record.read_text())
    content["profile"]["env"]["episode_s"] = value
    record.write_text(json.dumps(content))
    before = _files(data)
    done = _stage(in_process, copy, "rollouts")
    assert done.returncode == 1
    line = _error_line(done)
    assert (
        line == f"rollouts: error: data/smoke/expert/config.json: recorded settings: {words} "
        "(remake it: make expert PROFILE=smoke)"
    ), line
    assert _files(data) == before


@pytest.mark.parametrize(
    ("file", "stage", "edit", "words"),
    [
        (
            "labels.parquet",
            "ccwnet",
            lambda df: df.__setitem__("pursuit_angle_deg", np.inf),
            "column 'pursuit_angle_deg' holds inf",
        ),
        (
            "labels.parquet",
            "ccwnet",
            lambda df: df.loc.__setitem__((0, "split"), "tset"),
            "column 'split' holds 'tset', not one of train, val, test",
        ),
        (
            "rollouts.parquet",
            "labels",
            lambda df: df.loc.__setitem__((3, "lead_pos_n"), np.inf),
            "column 'lead_pos_n' holds inf",
        ),
        (
            "ccwnet/runs.parquet",
            "evaluate",
            lambda df: df.loc.__setitem__((0, "head"), "cmb"),
            "column 'head' holds 'cmb'",
        ),
        ("ccwnet/runs.parquet", "evaluate", lambda df: df.iloc[:0], "has no rows"),
        ("eval/metrics.parquet", "report", lambda df: df.iloc[:0], "has no rows"),
        ("expert/eval.parquet", "evaluate", lambda df: df.iloc[:0], "has no rows"),
    ],
)
def test_values_that_used_to_pass_are_refused(
    project, tmp_path, file, stage, edit, words, in_process
):
    copy = _copy(project, tmp_path)
    data = copy / "data" / "smoke"
    _frame_edit(data / file, edit)
    rerecord(data, data / file)
    before = _files(data)
    done = _stage(in_process, copy, stage)
    assert done.returncode == 1
    line = _error_line(done)
    assert f"data/smoke/{file}" in line and words in line, line
    assert _files(data) == before  # outputs untouched


@pytest.mark.parametrize("how", ["copied", "truncated", "pickle", "random"])
def test_evaluate_checks_each_model_file(project, tmp_path, how, in_process):
    copy = _copy(project, tmp_path)
    data = copy / "data" / "smoke"
    target = data / "ccwnet" / "cbm-causal-s0" / "model.pt"
    marker = tmp_path / "payload-ran"
    if how == "copied":
        shutil.copy(data / "ccwnet" / "capsule-causal-s0" / "model.pt", target)
        words = "is the model of run capsule-causal-s0, not cbm-causal-s0"
    elif how == "truncated":
        target.write_bytes(target.read_bytes()[:1000])
        words = "not a complete model file"
    elif how == "random":  # and its record forged to match: the diagnosis is the bytes, not code
        target.write_bytes(np.random.default_rng(1).bytes(target.stat().st_size))
        words = "not a model file: its bytes are not a torch archive"
    else:
        subprocess.run(
            [
                sys.executable,
                "-c",
                (
                    "import os, torch\n"
                    "class P:\n"
                    f"    def __reduce__(self): return (os.system, ('touch {marker}',))\n"
                    f"torch.save({{'state_dict': P()}}, '{target}')\n"
                ),
            ],
            check=True,
        )
        words = "refused, since loading them could run code"
    rerecord(data, target)
    before = _files(data)
    done = _stage(in_process, copy, "evaluate")
    assert done.returncode == 1
    line = _error_line(done)
    assert "cbm-causal-s0/model.pt" in line and words in line, line
    assert "(remake it: make ccwnet PROFILE=smoke)" in line
    assert _files(data) == before and not marker.exists()


def _times(data: Path) -> dict[str, tuple[int, bytes]]:
    return {
        str(p.relative_to(data)): (p.stat().st_mtime_ns, p.read_bytes()) for p in _data_files(data)
    }


def test_another_profiles_folder_is_refused_without_a_remake_hint_and_left_current(
    project, tmp_path
):
    copy = _copy(project, tmp_path)
    shutil.copytree(copy / "data" / "smoke", copy / "data" / "default")
    smoke = copy / "data" / "smoke"
    before = _times(smoke)
    cases = (
        ("labels", ()),
        ("labels", ("--data", "data/smoke")),
        ("expert", ("--data", "data/smoke")),
    )
    for stage, extra in cases:
        done = subprocess.run(
            [sys.executable, "-m", "pipeline.stages", stage, "--profile", "default", *extra],
            cwd=copy,
            capture_output=True,
            text=True,
        )
        assert done.returncode == 1
        line = _error_line(done)
        assert "holds the data of profile 'smoke', not 'default'" in line, line
        assert "remake it" not in line and "--profile default --data" not in line, line
    assert _times(smoke) == before, "a refused run changes nothing, file times included"
    done = subprocess.run(
        ["make", "-n", "report", "PROFILE=smoke"], cwd=copy, capture_output=True, text=True
    )
    assert done.returncode == 0 and "pipeline.stages" not in done.stdout, (
        "smoke stays current: " + done.stdout
    )


def test_bad_data_folders_and_disks_get_one_line(project, tmp_path, in_process):
    copy = _copy(project, tmp_path)
    (copy / "afile").write_text("")
    done = _stage(in_process, copy, "labels", "--data", "afile")
    assert done.returncode == 2 and "--data afile: is a file, not a folder" in done.stderr
    # A disk that refuses writes (full, read-only): one line, earlier outputs untouched.
    script = (
        "import errno, os, sys\n"
        "from pipeline.stages import labels\n"
        "def refuse(*a, **k): raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), 'data/smoke/x')\n"
        "labels.write_table = refuse\n"
        "labels.main(['--profile', 'smoke'])\n"
    )
    data = copy / "data" / "smoke"
    before = _files(data)
    done = subprocess.run([sys.executable, "-c", script], cwd=copy, capture_output=True, text=True)
    assert done.returncode == 1
    assert _error_line(done) == (
        "labels: error: data/smoke/x: No space left on device (the disk "
        "is full); earlier outputs are untouched"
    )
    after = _files(data)
    assert {k: v for k, v in after.items() if not k.startswith("provenance")} == {
        k: v for k, v in before.items() if not k.startswith("provenance")
    }


@pytest.mark.parametrize("stage", [*STAGES, "debrief"])
def test_a_file_size_limit_in_any_stage_is_one_line_and_changes_nothing(project, tmp_path, stage):
    """A disk that takes no more (here RLIMIT_FSIZE: every write past 4 KiB fails with EFBIG,
    in the stage and its workers), torch's model files included."""
    copy = _copy(project, tmp_path)
    data = copy / "data" / "smoke"
    before = _files(data)
    limit = 4096  # below every stage's first output; the stamps are current: none is written
    done = subprocess.run(
        [sys.executable, "-m", "pipeline.stages", stage, "--profile", "smoke"],
        cwd=copy,
        capture_output=True,
        text=True,
        timeout=600,
        preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)),
    )
    assert done.returncode == 1
    line = _error_line(done)
    assert line.startswith(f"{stage}: error: ") and line.endswith(
        "File too large (a file would pass the file-size limit, ulimit -f); earlier outputs "
        "are untouched"
    ), done.stderr[-2000:]
    assert _files(data) == before


# ---------------------------------------------------- interrupts, kills
def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _wait_for(proc: subprocess.Popen, text: bytes, seconds: float = 180) -> bytes:
    seen, deadline = b"", time.monotonic() + seconds
    while text not in seen and time.monotonic() < deadline:
        chunk = os.read(proc.stderr.fileno(), 4096)
        assert chunk, f"the stage ended before {text!r}: {seen.decode()[-2000:]}"
        seen += chunk
    return seen


def test_workers_die_with_a_killed_stage_and_write_nothing(project, tmp_path):
    copy = _copy(project, tmp_path)
    data = copy / "data" / "smoke"
    before = _files(data / "ccwnet")
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.stages", "ccwnet", "--profile", "smoke"],
        cwd=copy,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    _wait_for(proc, b"ccwnet:")  # its progress bar: the workers are starting
    deadline = time.monotonic() + 30
    while len(_children(proc.pid)) < SMOKE.ccwnet.workers and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # training
    workers = _children(proc.pid)
    assert len(workers) >= SMOKE.ccwnet.workers, "no worker processes"
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "a worker outlived its stage"
    time.sleep(1.0)
    assert _files(data / "ccwnet") == before  # the run folders are as they were


@pytest.mark.parametrize(
    ("stage", "started"),
    [("expert", b"expert: warm start"), ("ccwnet", b"ccwnet:"), ("evaluate", b"evaluate: flights")],
)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupt_is_one_line_and_leaves_nothing_behind(project, tmp_path, stage, started, sig):
    copy = _copy(project, tmp_path)
    data = copy / "data" / "smoke"
    before = _files(data)
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.stages", stage, "--profile", "smoke"],
        cwd=copy,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        **_DEFAULT_SIGINT,
    )
    _wait_for(proc, started)
    time.sleep(0.5)
    os.killpg(proc.pid, sig)  # as a terminal's Ctrl-C: to every process of the stage
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1
    text = err.decode()
    assert "Traceback" not in text, text[-3000:]
    assert (
        text.strip().splitlines()[-1]
        == f"{stage}: interrupted; outputs left as they were before the run"
    )
    after = _files(data)
    assert {k: v for k, v in after.items() if not k.startswith("provenance")} == {
        k: v for k, v in before.items() if not k.startswith("provenance")
    }
    assert not _dot_files(data), "a temporary file or staging folder was left"


def test_an_interrupt_while_starting_is_one_line(project, tmp_path):
    copy = _copy(project, tmp_path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.stages", "ccwnet", "--profile", "smoke"],
        cwd=copy,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        **_DEFAULT_SIGINT,
    )
    time.sleep(0.4)  # inside the imports of torch and the project
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    text = err.decode()
    assert proc.returncode == 1 and "Traceback" not in text, text[-3000:]
    assert text.strip().splitlines()[-1].startswith("ccwnet: interrupted")


def _group(group: int) -> list[int]:
    """The live (not zombie) processes of a process group."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == group and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def _wait_until_gone(group: int, seconds: float = 30.0) -> None:
    """Return once no live process of the process group is left (or after `seconds`)."""
    deadline = time.monotonic() + seconds
    while _group(group) and time.monotonic() < deadline:
        time.sleep(0.02)


SET = ("rollouts.n_workers=1", "report.alpha=0.1")
"""The recovery run's settings: one that changes no result, one that changes the report alone."""


def test_make_all_with_set_recovers_from_kills_in_a_folder_of_its_own(request, tmp_path):
    """`make all SET=...` in a fresh copy, interrupted and killed at random moments, then run
    to the end: every stage runs in data/smoke+<what changed>, with every table and model of
    the clean chain's but the report's, which says what was changed; nothing goes to
    data/smoke. (It runs beside the shared chain's build and reads that chain at the end.)"""
    copy = copy_project(tmp_path / "ccw")
    rng = np.random.default_rng(2026)
    cmd = [
        "make",
        "-C",
        str(copy),
        f"VENV={VENV}",
        "-o",
        f"{VENV}/.installed",
        "PROFILE=smoke",
        "all",
        f"SET={' '.join(SET)}",
    ]
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
            **_DEFAULT_SIGINT,
        )
        try:
            proc.wait(timeout=float(rng.uniform(3.0, 20.0)))
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, sig)
            proc.wait(timeout=120)
        _wait_until_gone(proc.pid)  # a killed group's last processes go
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    other = copy / "data" / "smoke+rollouts.n_workers-1+report.alpha-0.1"
    assert f"--data {other.relative_to(copy)}" in done.stdout
    assert not (copy / "data" / "smoke").exists(), "a SET run wrote into the profile's folder"
    clean = request.getfixturevalue("project") / "data" / "smoke"
    mine, theirs = digests(other), digests(clean)
    assert sorted(mine) == sorted(theirs)
    assert {k: v for k, v in mine.items() if not k.startswith("report/")} == {
        k: v for k, v in theirs.items() if not k.startswith("report/")
    }
    assert not _dot_files(other), "a temporary file or staging folder was left"
    flown = read_profile(other / "report" / "config.json", "report")
    assert flown.overrides == SET and flown.rollouts.n_workers == 1 and flown.report.alpha == 0.1
    check_upstream(flown, other, "report")  # every record still matches its files
    text = (other / "report" / "REPORT.md").read_text()
    changed = ", ".join(f"`{s}`" for s in SET)
    assert f"Settings changed from profile `smoke` for this run (`SET=`): {changed}" in text, text[
        :2000
    ]
    assert "the 90% t interval" in text
    assert make(copy, "-q", "report", f"SET={' '.join(SET)}").returncode == 0  # current


def test_inputs_made_from_other_upstream_outputs_are_refused(project, tmp_path, in_process):
    copy = _copy(project, tmp_path)
    data = copy / "data" / "smoke"
    record = data / "rollouts.json"
    content = json.loads(record.read_text())
    content["inputs"]["expert"] = "0123456789ab"  # flown by another expert than today's
    record.write_text(json.dumps(content))
    done = _stage(in_process, copy, "labels")
    assert done.returncode == 1
    assert _error_line(done) == (
        "labels: error: data/smoke/rollouts.json: was made from other expert outputs than those "
        "in data/smoke/expert/config.json (remake it: make rollouts PROFILE=smoke)"
    )


def test_rollouts_of_another_latent_width_are_refused(project, tmp_path, in_process):
    copy = _copy(project, tmp_path)
    data = copy / "data" / "smoke"
    last = f"z_{SMOKE.latent_width - 1}"
    _frame_edit(data / "rollouts.parquet", lambda df: df.drop(columns=last))
    rerecord(data, data / "rollouts.parquet")
    inputs = data / "donors" / "inputs.json"  # donors matched on these rollouts' rows
    inputs.write_text(
        json.dumps(
            {**json.loads(inputs.read_text()), "rollouts": digest(data / "rollouts.parquet")}
        )
    )
    rerecord(data, inputs)
    done = _stage(in_process, copy, "evaluate")
    assert done.returncode == 1
    assert _error_line(done) == (
        f"evaluate: error: data/smoke/rollouts.parquet: holds latents of width "
        f"{SMOKE.latent_width - 1}, the expert's are {SMOKE.latent_width} "
        f"(remake it: make rollouts PROFILE=smoke)"
    )


def test_donors_matched_on_other_labels_or_rows_are_refused(project, tmp_path, in_process):
    copy = _copy(project, tmp_path)
    data = copy / "data" / "smoke"
    inputs = data / "donors" / "inputs.json"
    content = json.loads(inputs.read_text())
    content["labels"] = "0" * 64  # matched on labels other than today's
    inputs.write_text(json.dumps(content))
    rerecord(data, inputs)
    for stage in ("ccwnet", "evaluate"):
        done = _stage(in_process, copy, stage)
        assert done.returncode == 1
        assert _error_line(done) == (
            f"{stage}: error: data/smoke/donors/donors.parquet: was matched on other labels than "
            f"data/smoke/labels.parquet (their SHA-256 differs) (remake it: make donors PROFILE=smoke)"
        )
    shutil.copy(project / "data" / "smoke" / "donors" / "inputs.json", inputs)
    rerecord(data, inputs)
    last_val = lambda df: df.drop(index=df.index[df["split"] == "val"][-1:])  # noqa: E731
    _frame_edit(data / "donors" / "donors.parquet", last_val)
    rerecord(data, data / "donors" / "donors.parquet")
    n_val = int(
        (pd.read_parquet(project / "data" / "smoke" / "labels.parquet")["split"] == "val").sum()
    )
    done = _stage(in_process, copy, "ccwnet")
    assert done.returncode == 1
    assert _error_line(done) == (
        f"ccwnet: error: data/smoke/donors/donors.parquet: has {n_val - 1} val queries, the val "
        f"split {n_val} rows (remake it: make donors PROFILE=smoke)"
    )
