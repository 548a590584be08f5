"""Independent jobs across spawned processes, results in job order, with a progress bar."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from tqdm import tqdm

__all__ = ["imap_jobs"]


def imap_jobs(
    fn: Callable[[Any], Any], jobs: Sequence[Any], workers: int, desc: str, unit: str
) -> Iterator[Any]:
    """fn(job) for every job, in job order; with workers > 1 in spawned processes.

    fn must be a module-level function. Spawn, not fork: the workers start clean of this
    process's torch threads and open files. Leaving the loop early terminates the workers.
    """
    with tqdm(total=len(jobs), desc=desc, unit=unit) as bar:
        if workers > 1:
            with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
                for out in pool.imap(fn, jobs):
                    bar.update()
                    yield out
        else:
            for job in jobs:
                out = fn(job)
                bar.update()
                yield out
