"""A progress bar that jobs in worker processes move as they go (units of work, not jobs).

`UnitBar(total, desc, unit)` is a context manager holding a queue: hand `bar.channel` to the
jobs (in their worker state), and each job calls `advance(channel, n)` after n units (an epoch,
say); a thread of this process moves the bar. On the Ray backend the channel is None and
`advance` does nothing (the fan-out's own bar counts the jobs).
"""

from __future__ import annotations

import multiprocessing as mp
import threading
from typing import Any

from tqdm import tqdm

from pipeline.infra.cluster import backend

__all__ = ["UnitBar", "advance"]


def advance(channel: Any, n: int = 1) -> None:
    """Move the bar behind channel by n units (nothing for None)."""
    if channel is not None:
        channel.put(n)


class UnitBar:
    """A tqdm bar of `total` units moved through a queue (see the module docstring)."""

    def __init__(self, total: int, desc: str, unit: str) -> None:
        self.total, self.desc, self.unit = total, desc, unit
        self.channel: Any = None

    def __enter__(self) -> UnitBar:
        self._bar = tqdm(total=self.total, desc=self.desc, unit=self.unit)
        if backend() == "local":
            self.channel = mp.get_context("spawn").SimpleQueue()
            self._thread = threading.Thread(target=self._drain, daemon=True)
            self._thread.start()
        return self

    def _drain(self) -> None:
        while (n := self.channel.get()) is not None:
            self._bar.update(n)

    def __exit__(self, *exc: Any) -> None:
        if self.channel is not None:
            self.channel.put(None)
            self._thread.join(timeout=5)
        self._bar.close()
