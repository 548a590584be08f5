"""A stage's peak memory: the memory of its process and every process under it, summed.

The stages' workers (flight pools, the ccwnet lanes) are child processes, so the process's own
high-water mark (`getrusage`) misses what they hold at the same moment; a daemon thread samples
the process tree through /proc instead. Each process counts its proportional set size (PSS:
pages shared by n processes count 1/n in each), since every worker maps the same ~300 MB of
torch and numpy: summed resident sizes counted those once per worker, twice the machine's
used memory for the expert's 17 processes. Without smaps_rollup (Linux < 4.14) the resident
size is the fallback; without /proc, the own and the largest child's high-water marks
(`resource.getrusage`), a lower bound.
"""

from __future__ import annotations

import os
import resource
import sys
import threading
from pathlib import Path

__all__ = ["PeakMemory", "tree_bytes"]

_PROC = Path("/proc")
_PAGE = os.sysconf("SC_PAGE_SIZE")  # POSIX, as `resource` above


def _parents() -> dict[int, list[int]]:
    """Every process's children, from /proc/<pid>/stat (the parent is the 4th field, after the
    parenthesised command, which may itself hold spaces and parentheses)."""
    children: dict[int, list[int]] = {}
    for entry in _PROC.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):  # the process ended while being read
            continue
        children.setdefault(int(fields[1]), []).append(int(entry.name))
    return children


def _process_bytes(pid: int) -> int:
    """One process's proportional set size (its resident size where the kernel has no
    smaps_rollup); 0 once it has ended."""
    try:
        for line in (_PROC / str(pid) / "smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1]) * 1024
    except FileNotFoundError:
        pass
    except (OSError, IndexError, ValueError):
        return 0
    try:
        return int((_PROC / str(pid) / "statm").read_text().split()[1]) * _PAGE
    except (OSError, IndexError, ValueError):
        return 0


def tree_bytes(root: int | None = None) -> int:
    """Memory of process `root` (this one by default) and all its descendants now: their
    proportional set sizes summed."""
    root = os.getpid() if root is None else root
    children, todo, total = _parents(), [root], 0
    while todo:
        pid = todo.pop()
        todo.extend(children.get(pid, ()))
        total += _process_bytes(pid)
    return total


def _rusage_peak_bytes() -> int:
    """The own and the largest waited-for child's high-water marks (kilobytes on Linux, bytes on macOS)."""
    unit = 1 if sys.platform == "darwin" else 1024
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return (own + child) * unit


class PeakMemory:
    """Samples the process tree's memory (tree_bytes) every `interval_s` while in its `with` block;
    `peak_bytes` is the largest sum seen (sampled, so a peak shorter than the interval may be missed)."""

    def __init__(self, interval_s: float = 0.5) -> None:
        self.interval_s = interval_s
        self.peak_bytes = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sampling = _PROC.is_dir() and (_PROC / str(os.getpid()) / "statm").exists()

    def _sample(self) -> None:
        self.peak_bytes = max(self.peak_bytes, tree_bytes())

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._sample()

    def __enter__(self) -> PeakMemory:
        if self._sampling:
            self._sample()
            self._thread = threading.Thread(target=self._run, name="peak-memory", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._sample()
        else:
            self.peak_bytes = max(self.peak_bytes, _rusage_peak_bytes())

    @property
    def peak_gib(self) -> float:
        return self.peak_bytes / 2**30
