"""The expert stage's training table as it grows (expert/training.parquet)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from aircraft.trail_env import TIME_LIMIT
from pipeline.flying.flights import Flight
from pipeline.tables.expert import TRAINING_SCHEMA

__all__ = ["TrainingLog", "flight_stats"]


@dataclass
class TrainingLog:
    """The training table as it grows, with the stage's clock and step count."""

    start: float
    rows: list[dict[str, Any]]
    timesteps: int = 0

    def add(self, **row: Any) -> None:
        base = {c.name: np.nan for c in TRAINING_SCHEMA.columns}
        base.update(timesteps=self.timesteps, seconds=time.perf_counter() - self.start, **row)
        self.rows.append(base)

    def frame(self) -> pd.DataFrame:
        df = pd.DataFrame(self.rows, columns=TRAINING_SCHEMA.names)
        for col in TRAINING_SCHEMA.columns:
            if col.dtype == "int64":
                df[col.name] = df[col.name].astype("int64")
            elif col.dtype == "float64":
                df[col.name] = df[col.name].astype("float64")
        return df


def flight_stats(flights: list[Flight]) -> dict[str, Any]:
    steps = sum(f.summary["steps"] for f in flights)
    return {
        "in_cone": sum(int(f.trace["in_cone"].sum()) for f in flights) / steps,
        "mean_return": float(np.mean([f.summary["return"] for f in flights])),
        "episode_len": float(np.mean([f.summary["steps"] for f in flights])),
        "terminations": sum(f.summary["termination"] != TIME_LIMIT for f in flights),
        "safety_violations": sum(f.summary["safety_violations"] for f in flights) / steps,
    }
