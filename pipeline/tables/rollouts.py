"""Stage `rollouts`' table: every logged step of the frozen expert (data/README.md)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq

from aircraft.trail_env import (
    ACTION_NAMES,
    EPISODE_ENDS,
    OBSERVATION_NAMES,
    SAFETY_NAMES,
    STATE_NAMES,
)
from pipeline.infra.artifacts import ArtifactError, Column, Schema, read_table, reading

__all__ = ["latent_width", "read_rollouts", "rollout_schema"]


def rollout_schema(latent_dim: int) -> Schema:
    """The columns of rollouts.parquet for an expert with the given latent width."""
    f32 = lambda name, doc: Column(name, "float32", doc)  # noqa: E731
    f64 = lambda name, doc: Column(name, "float64", doc)  # noqa: E731
    cols = [
        Column("episode", "int64", "episode index within the dataset"),
        Column("seed", "int64", "env seed of the episode"),
        Column("step", "int64", "agent step within the episode, from 0"),
        f64("t_s", "time since reset, s"),
        *(f32(f"x_{n}", f"observation {n} (see aircraft.trail_env)") for n in OBSERVATION_NAMES),
        *(f32(f"z_{i}", f"latent Z unit {i} (rollouts.latent_layers)") for i in range(latent_dim)),
        *(f32(f"y_{n}", f"expert action, {n} channel, [-1, 1]") for n in ACTION_NAMES),
        *(
            f32(f"a_{n}", f"flown action, {n} channel (y plus noise, clipped)")
            for n in ACTION_NAMES
        ),
        *(f64(f"lead_{n}", f"lead {n} (NED ft, ft/s, rad, g)") for n in STATE_NAMES),
        *(f64(f"chase_{n}", f"chase {n} (NED ft, ft/s, rad, g)") for n in STATE_NAMES),
        f64("range_ft", "range chase-lead, ft"),
        f64("aspect_deg", "aspect off the lead's tail, deg"),
        Column("in_cone", "bool", "inside the extended-trail cone"),
        *(f64(f"safety_{n}", f"soft-limit {n} (> 0 = violated)") for n in SAFETY_NAMES),
        f64("reward", "reward of the transition from this step"),
        Column("terminated", "bool", "the transition ended the episode at a hard limit"),
        Column("truncated", "bool", "the transition reached the time limit"),
        Column(
            "termination",
            "string",
            "how the episode ended, on its last row; '' before",
            values=("", *EPISODE_ENDS),
        ),
    ]
    return Schema(
        "rollouts", tuple(cols), target="rollouts", nonempty=True, key=("episode", "step")
    )


def latent_width(path: Path | str) -> int:
    """The number of latent columns z_* of rollouts.parquet (ArtifactError if none)."""
    with reading(path, "rollouts", "parquet file") as path:
        names = pq.read_schema(path).names
    width = sum(n.startswith("z_") for n in names)
    if width == 0:
        raise ArtifactError(path, "missing column 'z_0'", "rollouts")
    return width


def read_rollouts(path: Path | str, columns: list[str] | None = None) -> pd.DataFrame:
    """rollouts.parquet, checked against its schema (the latent width read from the file)."""
    return read_table(path, rollout_schema(latent_width(path)), columns)
