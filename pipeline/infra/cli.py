"""What every stage's command line shares: --profile and --data, provenance, one-line errors."""

from __future__ import annotations

import argparse
import atexit
import contextlib
import errno
import os
import re
import shlex
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import NoReturn

import pandas as pd
from tqdm import tqdm

from pipeline.config import Profile
from pipeline.infra.artifacts import ArtifactError, Column, Schema, leftovers, replaced, write_table
from pipeline.infra.graph import STAGES
from pipeline.infra.lock import FolderInUse, writing
from pipeline.infra.memory import PeakMemory
from pipeline.infra.provenance import check_upstream, invalidate, refresh
from pipeline.profiles import profile_from

__all__ = [
    "TIMING_SCHEMA",
    "StageError",
    "in_checkout",
    "parse_stage_args",
    "remake_command",
    "run_stage",
    "set_option",
    "show_option",
    "stage_main",
]


class StageError(Exception):
    """A user-facing failure of a stage: printed as one line, exit status 1."""


def parse_stage_args(
    name: str,
    description: str,
    argv: list[str] | None,
    extra: Callable[[argparse.ArgumentParser], None] | None = None,
) -> tuple[Profile, Path, argparse.Namespace]:
    """The stage's profile, its data folder (default data/<profile>) and any extra arguments;
    its messages name it as `pipeline.stages <name>`, as it is run."""
    parser = argparse.ArgumentParser(prog=f"pipeline.stages {name}", description=description)
    parser.add_argument("--profile", default="default", help="smoke, default or paper")
    parser.add_argument("--data", type=Path, default=None, help="data folder (data/<profile>)")
    set_option(parser)
    if extra is not None:
        extra(parser)
    args = parser.parse_args(argv)
    try:
        profile = profile_from(args.profile, args.set)
    except ValueError as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    data = args.data or Path("data") / profile.name
    if data.exists() and not data.is_dir():
        parser.exit(2, f"{parser.prog}: error: --data {data}: is a file, not a folder\n")
    if profile.overrides and data.resolve() == (Path.cwd() / "data" / profile.base).resolve():
        parser.exit(
            2,
            f"{parser.prog}: error: settings changed by --set go to data/{profile.name}, "
            f"never into the {profile.base} profile's data/{profile.base}\n",
        )
    return profile, data, args


def set_option(parser: argparse.ArgumentParser) -> None:
    """--set key=value (repeatable; Make's SET= arrives through the environment instead)."""
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change a setting of the profile, e.g. ccwnet.train.epochs=40; the "
        "run's data go to a folder of their own",
    )


def show_option(parser: argparse.ArgumentParser) -> None:
    """--show: print how the stage's outputs were made and what they hold; change nothing."""
    parser.add_argument("--show", action="store_true", help=show_option.__doc__.split(": ", 1)[1])


def remake_command(stage: str, profile: Profile, data: Path) -> str:
    """The command that (re)makes a stage's outputs in data: `make` from the checkout's root for
    the profile's own folder, else the stage's own command line (quoted for a shell)."""
    if in_checkout() and data.resolve() == (Path.cwd() / "data" / profile.name).resolve():
        return f"make {stage} {profile.make_args()}"
    where = shlex.quote(str(data))
    if stage == "all":
        args = f"{profile.stage_args()} --data {where}"
        return f"each stage in turn, python -m pipeline.stages <stage> {args}"
    return f"python -m pipeline.stages {stage} {profile.stage_args()} --data {where}"


def in_checkout() -> bool:
    """Whether this process runs at the root of the project's checkout (where `make` works)."""
    here = Path.cwd()
    return (here / "Makefile").is_file() and (here / "pipeline" / "stages").is_dir()


_DISK_HINTS = {
    errno.ENOSPC: "the disk is full",
    errno.EFBIG: "a file would pass the file-size limit, ulimit -f",
    errno.EROFS: "the disk is read-only",
    errno.EACCES: "no permission",
    errno.EDQUOT: "over the disk quota",
}


def _disk_problem(err: OSError) -> str:
    """One line for a failed read or write: the file where known, what the system said and,
    for the usual causes, what it means. pyarrow's errors carry their errno in the text."""
    number = err.errno
    if number is None:
        found = re.search(r"\[errno (\d+)\]", str(err))
        number = int(found.group(1)) if found else None
    what = f"{err.filename}: " if err.filename else ""
    said = err.strerror or (os.strerror(number) if number else str(err))
    hint = _DISK_HINTS.get(number)
    return f"{what}{said}" + (f" ({hint})" if hint else "")


def _interrupted(name: str, since: int) -> str:
    done = replaced()[since:]
    if not done:
        return f"{name}: interrupted; outputs left as they were before the run"
    return (
        f"{name}: interrupted after replacing {', '.join(str(p) for p in done)}; "
        f"the rest is as before the run, and Make reruns the stage"
    )


def run_stage(
    name: str,
    body: Callable[[], None],
    profile: Profile,
    data: Path,
    writes: bool = True,
    locked: bool | None = None,
) -> None:
    """Run a stage's body; known failures, Ctrl-C and SIGTERM end it with one line and a
    non-zero exit, its earlier outputs untouched.

    A run that writes into the folder (`locked`, by default `writes`) holds the folder's lock
    throughout, or is refused in one line while another process holds it. A stage's writing run
    first refuses inputs made under another profile or changed since they were made; an error
    about a file marks the stage that makes it out of date, so that the command it names
    remakes it. A successful run removes what interrupted runs of its own outputs left and
    records its wall-clock time in <data>/timings/<name>.parquet.
    """
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # a kill is an interrupt
    start, since = time.perf_counter(), len(replaced())
    locked = writes if locked is None else locked
    try:
        # Everything that writes, the removal of what killed runs left included, is inside the
        # lock: a staging folder is removed only while no other live run can hold one.
        with writing(data, name) if locked else contextlib.nullcontext():
            with PeakMemory() as memory:
                if writes:
                    check_upstream(profile, data, name)
                    refresh(profile, data, [name])
                    since = len(replaced())  # a refreshed stamp is not an output
                body()
            if writes:
                _finish(name, data, time.perf_counter() - start, memory.peak_gib)
    except ArtifactError as err:
        if err.target in STAGES:
            invalidate(data, err.target)
            _fail(f"{name}: error: {err.line(remake_command(err.target, profile, data))}")
        _fail(f"{name}: error: {err.line()}")
    except (StageError, FolderInUse) as err:
        _fail(f"{name}: error: {err}")
    except OSError as err:
        _fail(f"{name}: error: {_disk_problem(err)}; earlier outputs are untouched")
    except KeyboardInterrupt:
        _close_bars()
        _leave_interrupted(_interrupted(name, since))


def _finish(name: str, data: Path, seconds: float, peak_gib: float) -> None:
    """After a successful run: remove what interrupted runs of its outputs left, record its time."""
    for out in STAGES[name].outputs:
        for left in leftovers(data / out):
            left.unlink() if left.is_file() else shutil.rmtree(left, True)
    row = {
        "stage": name,
        "seconds": seconds,
        "peak_gib": peak_gib,
        "finished_utc": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    write_table(pd.DataFrame([row]), data / "timings" / f"{name}.parquet", TIMING_SCHEMA)


def _close_bars() -> None:
    """Close the progress bars a failure left open (a bar closes itself on its garbage
    collection, after the error's line otherwise), so that the error's line is the last."""
    for bar in list(getattr(tqdm, "_instances", ())):
        bar.close()


def _fail(line: str) -> NoReturn:
    _close_bars()
    sys.exit(line)


def _leave_interrupted(message: str) -> None:
    """Print the interrupt's one line and exit 1 without the interpreter's teardown.

    After a Ctrl-C that lands as a stage starts its work, the teardown of the native libraries'
    threads can abort the process ("terminate called without an active exception", exit -6:
    measured once in 18 interrupts of `evaluate` at its first flight). Every output is already
    as it should be by then, so the Python exit handlers run (pools, Ray, progress bars) and
    the process ends without the rest.
    """
    print(message, file=sys.stderr)
    # An exit handler can fail on a pipe a killed worker held (ConnectionResetError, seen once
    # when Ctrl-C landed as the workers started): the interrupt's line stays the only one.
    sys.unraisablehook = lambda unraisable: None
    threading.excepthook = lambda args: None  # and so can a pool's result-handler thread
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(1)


def stage_main(
    name: str,
    description: str,
    run: Callable[[Profile, Path], object],
    show: Callable[[Profile, Path], None],
    argv: list[str] | None = None,
) -> None:
    """A stage's command line: `run(profile, data)`, or with --show `show(profile, data)`."""
    profile, data, args = parse_stage_args(name, description, argv, show_option)
    if args.show:
        run_stage(name, lambda: show(profile, data), profile, data, writes=False)
    else:
        run_stage(name, lambda: run(profile, data), profile, data)


TIMING_SCHEMA = Schema(
    "timings/<stage>",
    (
        Column("stage", "string", "the stage (its Make target)", values=tuple(STAGES)),
        Column("seconds", "float64", "wall-clock seconds of the stage's last successful run"),
        Column(
            "peak_gib",
            "float64",
            "its peak memory, GiB: the proportional set sizes of the stage's "
            "process and its workers summed, sampled every 0.5 s",
        ),
        Column("finished_utc", "string", "when it finished, ISO 8601 UTC"),
    ),
    target="all",
)
