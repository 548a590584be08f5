"""Seconds of a training epoch's parts, lap by lap, for its history row."""

from __future__ import annotations

import time

__all__ = ["PARTS", "Clock"]

PARTS = ("references", "targets", "steps", "validation")
"""An epoch's timed parts: the Polyak refresh and the reference models' features, the causal
members' targets, the training steps, the validation."""


class Clock:
    """An epoch's laps, from when it was made."""

    def __init__(self) -> None:
        self.start = self.last = time.perf_counter()
        self.laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name] = now - self.last
        self.last = now

    def seconds(self) -> dict[str, float]:
        """seconds (the whole epoch) and seconds_<part> (NaN for a part the epoch skipped)."""
        parts = {f"seconds_{k}": self.laps.get(k, float("nan")) for k in PARTS}
        return {"seconds": self.last - self.start, **parts}
