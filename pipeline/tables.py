"""The tables of the expert and the rollouts, and what every table shares.

Schemas, readers and row builders in the order of data/README.md, which documents each column.
The labels' tables are in `pipeline.label_tables` and those of CCW-Net's runs and what is made
from them in `pipeline.run_tables`: a stage's code hashes cover only the tables it imports, so
that a new label column does not rerun the expert, nor a new diagnostic the labels. Schemas
know the Make target that writes their table, so that a bad or missing file names the command
that remakes it.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from aircraft.hand_plans import HAND_PLANS
from aircraft.trail_env import (
    ACTION_NAMES,
    EPISODE_ENDS,
    OBSERVATION_NAMES,
    SAFETY_NAMES,
    STATE_NAMES,
)
from pipeline.artifacts import ArtifactError, Column, Schema, read_table, reading
from pipeline.flights import GENERATED, Flight
from pipeline.provenance import STAGES

__all__ = [
    "EVAL_SCHEMA",
    "EXPERT_BASELINES",
    "EXPERT_RUN",
    "FLIGHT_COLUMNS",
    "SPLITS",
    "TIMING_SCHEMA",
    "TRAINING_SCHEMA",
    "RunKey",
    "episode_frame",
    "latent_width",
    "read_rollouts",
    "rollout_schema",
]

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

# ------------------------------------------------------------------ expert
TRAINING_SCHEMA = Schema(
    "expert/training",
    (
        Column(
            "phase",
            "string",
            "bc (coach-flown data), dagger (round k) or ppo",
            values=("bc", "dagger", "ppo"),
        ),
        Column("update", "int64", "round or PPO update index within the phase"),
        Column("timesteps", "int64", "env steps spent so far in the stage"),
        Column("in_cone", "float64", "in-cone fraction of the steps flown in this update"),
        Column("mean_return", "float64", "mean return of the episodes that ended", True),
        Column("episode_len", "float64", "mean length of the episodes that ended, steps", True),
        Column("terminations", "int64", "episodes ended by a hard limit (not the time limit)"),
        Column("safety_violations", "float64", "fraction of steps with a soft-limit violation"),
        Column("loss", "float64", "BC: imitation MSE; PPO: total loss of the update", True),
        Column("value_loss", "float64", "PPO value loss", True),
        Column("approx_kl", "float64", "PPO approximate KL of the update", True),
        *(
            Column(
                f"cost_{n}",
                "float64",
                f"PPO: mean {n} constraint cost per step of the "
                "rollout (the soft limit's positive part)",
                True,
            )
            for n in SAFETY_NAMES
        ),
        *(
            Column(
                f"multiplier_{n}",
                "float64",
                f"PPO: the {n} penalty weight the rollout was "
                "flown with (the Lagrange multiplier when lagrangian)",
                True,
            )
            for n in SAFETY_NAMES
        ),
        Column(
            "validation",
            "float64",
            "in-cone fraction on the validation seeds, where the "
            "checkpoint was validated (after the warm start, then every few PPO updates)",
            True,
        ),
        Column("seconds", "float64", "wall-clock seconds since the stage started"),
    ),
    target="expert",
)
EXPERT_BASELINES = ("teacher", "paper_teacher")
"""The policies of expert/eval.parquet the expert is compared with, flight by flight (paired)."""
EVAL_SCHEMA = Schema(
    "expert/eval",
    (
        Column(
            "policy",
            "string",
            "who flew: the planner, the reactive teacher, the reactive teacher on the "
            "paper's fixed throttle (paper_teacher, when the task has the chase autothrottle) "
            "or the expert",
            values=("planner", "teacher", "paper_teacher", "expert"),
        ),
        Column(
            "plan",
            "string",
            "the lead's plan: generated (from the seed) or a hand-written "
            "plan's name (aircraft.hand_plans)",
            values=(GENERATED, *HAND_PLANS),
        ),
        Column("seed", "int64", "held-out env seed"),
        *FLIGHT_COLUMNS,
        Column("fallbacks", "int64", "the planner's decisions that found no finite candidate "
               "and flew the reactive teacher's action (0 for other policies)"),
    ),
    target="expert",
    nonempty=True,
)


# ---------------------------------------------------------------- rollouts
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
    return Schema("rollouts", tuple(cols), target="rollouts", nonempty=True)


def episode_frame(flight: Flight) -> pd.DataFrame:
    """One flight's trace as rollout rows."""
    tr, steps = flight.trace, flight.summary["steps"]
    cols: dict[str, np.ndarray] = {
        "episode": np.full(steps, flight.summary["episode"], np.int64),
        "seed": np.full(steps, flight.summary["seed"], np.int64),
        "step": np.arange(steps, dtype=np.int64),
        "t_s": tr["t_s"].astype(np.float64),
    }
    for block, names, key in (
        ("x", OBSERVATION_NAMES, "obs"), ("y", ACTION_NAMES, "y"), ("a", ACTION_NAMES, "flown"),
        ("lead", STATE_NAMES, "lead"), ("chase", STATE_NAMES, "chase"),
        ("safety", SAFETY_NAMES, "safety"),
    ):  # fmt: skip
        cols.update({f"{block}_{n}": tr[key][:, i] for i, n in enumerate(names)})
    cols.update({f"z_{i}": tr["z"][:, i] for i in range(tr["z"].shape[1])})
    cols.update(
        range_ft=tr["range_ft"], aspect_deg=tr["aspect_deg"], in_cone=tr["in_cone"].astype(bool),
        reward=tr["reward"].astype(np.float64), terminated=tr["terminated"].astype(bool),
        truncated=tr["truncated"].astype(bool),
    )  # fmt: skip
    ending = np.full(steps, "", dtype=object)
    ending[-1] = flight.summary["termination"]
    cols["termination"] = ending
    return pd.DataFrame(cols)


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


# ----------------------------------------------------------------- timings
TIMING_SCHEMA = Schema(
    "timings/<stage>",
    (
        Column("stage", "string", "the stage (its Make target)", values=tuple(STAGES)),
        Column("seconds", "float64", "wall-clock seconds of the stage's last successful run"),
        Column("finished_utc", "string", "when it finished, ISO 8601 UTC"),
    ),
    target="all",
)
