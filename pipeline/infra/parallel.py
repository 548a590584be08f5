"""Independent jobs across spawned processes, results in job order: the one process pool.

Each worker builds its state once (`make_state(*args)`: simulators, a dataset) and runs every
job it is handed as `fn(state, job)`. With one worker everything runs in this process, with
identical results.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from multiprocessing.pool import TERMINATE
from typing import Any, NamedTuple

from tqdm import tqdm

__all__ = [
    "FanOut",
    "Job",
    "WorkerPool",
    "counted",
    "ignoring_sigint",
    "imap_jobs",
    "quiet_broken_connections",
    "split_longest_first",
]

_STATE: Any = None  # a worker process's own state
_PR_SET_PDEATHSIG = 1


def die_with_parent(parent: int) -> None:
    """Have the kernel kill this process when its parent dies (Linux), and leave Ctrl-C to the
    parent: a worker never outlives its stage or prints its own traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # the parent died before the line above
        os._exit(1)


@contextlib.contextmanager
def ignoring_sigint() -> Iterator[None]:
    """Start processes inside this block with Ctrl-C ignored (Python keeps an ignored SIGINT
    ignored at start-up), e.g. a library's own worker processes."""
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def quiet_broken_connections() -> None:
    """From now on, drop the tracebacks of broken pipes and sockets that multiprocessing's
    helper threads report: killing workers that are still receiving breaks them. (Seen: the
    resource sharer thread, which hands workers the file descriptors of torch tensors over a
    socket, printed a ConnectionResetError when Ctrl-C killed the workers mid-handshake.)"""
    if getattr(sys.excepthook, "quiet_broken_connections", False):
        return
    previous, previous_thread = sys.excepthook, threading.excepthook

    def hook(kind, value, tb) -> None:
        if not issubclass(kind, (ConnectionError, EOFError)):
            previous(kind, value, tb)

    def thread_hook(args) -> None:
        if not issubclass(args.exc_type, (ConnectionError, EOFError)):
            previous_thread(args)

    hook.quiet_broken_connections = True  # type: ignore[attr-defined]
    sys.excepthook, threading.excepthook = hook, thread_hook


def _init(make_state: Callable[..., Any] | None, args: tuple, parent: int) -> None:
    global _STATE
    die_with_parent(parent)
    _STATE = make_state(*args) if make_state is not None else None


def _call(item: tuple[Callable[[Any, Any], Any], Any]) -> Any:
    fn, job = item
    return fn(_STATE, job)


class WorkerPool:
    """Processes that each hold a state built once; `imap` keeps job order.

    Spawn, not fork: the workers start clean of this process's torch threads and open files.
    Functions and state factories must be module-level (they are pickled by name).
    """

    def __init__(
        self, workers: int, make_state: Callable[..., Any] | None = None, args: tuple = ()
    ) -> None:
        if workers > 1:
            with ignoring_sigint():  # from their first instruction, not from _init on
                self._pool = mp.get_context("spawn").Pool(
                    workers, _init, (make_state, args, os.getpid())
                )
        else:
            self._pool = None
            self._state = make_state(*args) if make_state is not None else None

    def imap(self, fn: Callable[[Any, Any], Any], jobs: Iterable[Any]) -> Iterator[Any]:
        """fn(state, job) for every job, in job order."""
        if self._pool is None:
            return (fn(self._state, job) for job in jobs)
        return self._pool.imap(_call, ((fn, job) for job in jobs))

    def close(self, graceful: bool = True) -> None:
        """Stop the workers: gracefully when every job is done, at once otherwise (results
        not yet taken are dropped)."""
        if self._pool is None:
            return
        if graceful:
            self._pool.close()
            self._pool.join()
            return
        # Pool.terminate() can wait forever: an idle worker holds the task queue's lock, and
        # one that a signal killed never gives it back. Stop the pool's upkeep (no respawns),
        # drop its exit handler (it would wait on that lock too) and kill every worker.
        pool = self._pool
        quiet_broken_connections()
        pool._state = pool._worker_handler._state = TERMINATE
        pool._change_notifier.put(None)
        pool._terminate.cancel()
        workers = list(pool._pool)
        for worker in workers:
            worker.kill()
        for worker in workers:
            worker.join(timeout=5)

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(graceful=exc_type is None)


class FanOut(NamedTuple):
    """Jobs to run as fn(state, job), in job order, each worker's state made once."""

    fn: Callable[[Any, Any], Any]
    """What a worker runs for one job."""
    jobs: Sequence[Any]
    """The jobs."""
    workers: int
    """Processes (or Ray actors) at most."""
    desc: str
    """The progress bar's label."""
    unit: str
    """What one job is called on the bar."""
    make_state: Callable[..., Any] | None = None
    """Builds a worker's state from args (None: the state is None)."""
    args: tuple = ()
    """make_state's arguments."""

    @property
    def processes(self) -> int:
        """Workers to start: no more than there are jobs."""
        return max(1, min(self.workers, len(self.jobs)))


def counted(work: FanOut, results: Iterator[Any], suffix: str = "") -> Iterator[Any]:
    """results, one per job, under a progress bar."""
    with tqdm(total=len(work.jobs), desc=work.desc + suffix, unit=work.unit) as bar:
        for out in results:
            bar.update()
            yield out


def imap_jobs(work: FanOut) -> Iterator[Any]:
    """Every job's result, in job order, from up to `work.workers` local processes, with a
    progress bar. Leaving the loop early terminates the workers."""
    with WorkerPool(work.processes, work.make_state, work.args) as pool:
        yield from counted(work, pool.imap(work.fn, work.jobs))


class Job(NamedTuple):
    """Some members of one group, run as one job."""

    key: Any
    """The group's key."""
    members: tuple[Any, ...]
    """The members."""


def _schedule_length(jobs: Sequence[Job], cost: dict[Any, float], workers: int) -> float:
    """When the last of `workers` processes ends, each taking the next job (longest first)."""
    loads = [0.0] * workers
    for key, members in sorted(jobs, key=lambda j: -cost[j.key] * len(j.members)):
        loads[loads.index(min(loads))] += cost[key] * len(members)
    return max(loads)


def split_longest_first(
    groups: Sequence[tuple[Any, Sequence[Any], float]], workers: int
) -> list[Job]:
    """Groups (key, members, cost of a member) as jobs (key, members) for `workers` processes
    that take them longest first, in that order: the longest job that has several members is
    halved (its first half apart from the rest) as long as that shortens the schedule."""
    cost = {key: c for key, _, c in groups}
    jobs = [Job(key, tuple(members)) for key, members, _ in groups]
    while True:
        splittable = [j for j in jobs if len(j.members) > 1]
        if not splittable:
            break
        longest = max(splittable, key=lambda j: cost[j.key] * len(j.members))
        half = (len(longest.members) + 1) // 2
        split = [j for j in jobs if j != longest] + [
            Job(longest.key, longest.members[:half]),
            Job(longest.key, longest.members[half:]),
        ]
        if _schedule_length(split, cost, workers) >= _schedule_length(jobs, cost, workers):
            break
        jobs = split
    return sorted(jobs, key=lambda j: -cost[j.key] * len(j.members))
