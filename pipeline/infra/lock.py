"""One writer per data folder: an exclusive OS lock on `<data>/.lock` that dies with its process.

Every run that writes into a data folder (a stage, a debrief, the stamp refresh Make runs before
it plans, `make verify`, which dates stamps forward) holds the folder's lock from before it
touches anything until its last file is in place. A second writer is refused at once, in one
line that names the folder, the running stage and its PID, and touches nothing: two runs of one
stage would otherwise each delete the other's staging folder, and a stage reading a folder that
another stage is replacing would read half of each.

The lock is the kernel's (`flock`): it goes when its process ends, however it ends (a SIGKILL
included), so no crash leaves a folder locked. The lock file's text only says who holds it, for
the refusal and `make list`; whether the folder is in use is always asked of the kernel.
Readers (`make list`, `--show`, check-reproduction) take no lock.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

__all__ = ["LOCK_NAME", "FolderInUse", "Holder", "holder", "writing"]

LOCK_NAME = ".lock"
"""The lock file in a data folder (a dot-file: never part of a stage's outputs)."""

_PATIENCE_S = 0.25
"""How long a writer retries before it is refused: long enough to outlast a reader's probe of
the lock (microseconds), short enough that the refusal is at once."""


@dataclass(frozen=True)
class Holder:
    """Who holds a data folder's lock."""

    what: str
    """The stage (or `verify`, or Make's stamp refresh) that holds it."""
    pid: int
    """Its process id (0 when it had not said yet)."""
    since: str
    """When it took the lock, ISO 8601 UTC ('' when it had not said yet)."""

    def line(self) -> str:
        pid = f"PID {self.pid}" if self.pid else "PID not yet written"
        since = f", since {self.since.replace('T', ' ').replace('+00:00', ' UTC')}" * bool(
            self.since
        )
        return f"{self.what} ({pid}{since})"


class FolderInUse(Exception):
    """Another live process holds the data folder's lock; the message is one line."""

    def __init__(self, data: Path, by: Holder):
        self.data, self.by = data, by
        super().__init__(
            f"{data} is in use by {by.line()}; one run writes into a data folder at a time, so "
            f"nothing was started or changed: run this again when that one ends"
        )


def _said(fd: int) -> Holder:
    """What the holder wrote into the lock file (it may not have written yet)."""
    try:
        said = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        return Holder(str(said["what"]), int(said["pid"]), str(said["since"]))
    except (ValueError, KeyError, TypeError, OSError):
        return Holder("another run", 0, "")


@contextlib.contextmanager
def writing(data: Path, what: str) -> Iterator[None]:
    """Hold data's lock for this block, as `what`; FolderInUse if another process holds it."""
    data.mkdir(parents=True, exist_ok=True)
    # os.open's descriptors are not inherited by the spawned workers (PEP 446): the lock is
    # this process's alone, and it ends with it.
    fd = os.open(data / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        deadline = time.monotonic() + _PATIENCE_S
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise FolderInUse(data, _said(fd)) from None
                time.sleep(0.02)
        since = datetime.now(UTC).isoformat(timespec="seconds")
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"what": what, "pid": os.getpid(), "since": since}).encode(), 0)
        try:
            yield
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # releases the lock


def holder(data: Path) -> Holder | None:
    """Who holds data's lock now; None when nobody does."""
    try:
        fd = os.open(data / LOCK_NAME, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _said(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def main(argv: list[str] | None = None) -> None:
    """`python -m pipeline.infra.lock FOLDER`: exit 1 with the in-use line while a run holds
    FOLDER's lock (what `make clean` asks before it deletes a folder)."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(prog="pipeline.infra.lock", description=main.__doc__)
    parser.add_argument("folder", type=Path)
    parser.add_argument("--doing", default="this", help="what would be done, for the message")
    args = parser.parse_args(argv)
    using = holder(args.folder)
    if using is not None:
        sys.exit(
            f"{args.doing}: error: {args.folder} is in use by {using.line()}; nothing was "
            f"deleted: run this again when that one ends"
        )


if __name__ == "__main__":
    main()
