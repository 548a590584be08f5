"""What every table shares: the splits, a run's key and the per-flight summary columns."""

from __future__ import annotations

from typing import NamedTuple

from aircraft.trail_env import EPISODE_ENDS
from pipeline.infra.artifacts import Column

__all__ = ["EXPERT_RUN", "FLIGHT_COLUMNS", "SPLITS", "RunKey"]

SPLITS = ("train", "val", "test")
"""The values of labels.parquet's `split`."""


class RunKey(NamedTuple):
    """One CCW-Net run (or the frozen expert, EXPERT_RUN): the key of every per-run table."""

    head: str
    regime: str
    seed: int

    @property
    def name(self) -> str:
        """The run's folder name under ccwnet/: <head>-<regime>-s<seed>."""
        return f"{self.head}-{self.regime}-s{self.seed}"


EXPERT_RUN = RunKey("expert", "expert", -1)
"""How per-run tables list the frozen expert."""

FLIGHT_COLUMNS = (
    Column("steps", "int64", "agent steps flown"),
    Column("in_cone", "float64", "in-cone fraction of the full flight (early end = outside)"),
    Column("time_outside_s", "float64", "seconds outside the cone (early end = outside)"),
    Column("worst_range_ft", "float64", "largest range excursion outside the band, ft"),
    Column("worst_aspect_deg", "float64", "largest aspect excursion outside the band, deg"),
    Column("safety_violations", "int64", "steps with a soft-limit violation"),
    Column("return", "float64", "episode return"),
    Column("termination", "string", "how the flight ended", values=EPISODE_ENDS),
)
"""The per-flight summary columns that every table of flights shares (see Flight.summary)."""
