"""Stage `rollouts`: fly the frozen expert and log every agent step (`make rollouts`).

Episode e is flown with env seed `rollouts.seed + e`, across processes, and written in episode
order, one row group per batch, to <data>/rollouts.parquet (renamed into place when complete).
Each row is one agent step t: the observation X the expert saw, its latent Z and its action Y,
the state of both aircraft and the trail geometry at t, then the reward and end flags of the
transition that followed. With `action_noise` > 0 the flown action `a_*` is Y plus Gaussian
noise (for coverage of nearby states); `y_*` is always the expert's own action.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from aircraft.trail_env import OBSERVATION_NAMES, SAFETY_NAMES, STATE_NAMES
from pipeline.artifacts import (
    ArtifactError,
    Column,
    Schema,
    TableWriter,
    read_table,
    require,
)
from pipeline.backbone import Backbone
from pipeline.cli import StageError, parse_stage_args, run_stage
from pipeline.config import HELD_OUT_SEED, Profile, write_config
from pipeline.flights import Flight, FlightPool, Sortie

__all__ = ["ACTION_NAMES", "collect", "main", "read_rollouts", "rollout_schema"]

ACTION_NAMES = ("pitch", "roll")
"""The expert's two action channels: load-factor and roll-rate target increments, in [-1, 1]."""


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
        *(f32(f"z_{i}", f"expert latent unit {i}") for i in range(latent_dim)),
        *(f32(f"y_{n}", f"expert action, {n} channel, [-1, 1]") for n in ACTION_NAMES),
        *(f32(f"a_{n}", f"flown action, {n} channel (y plus noise, clipped)") for n in ACTION_NAMES),
        *(f64(f"lead_{n}", f"lead {n} (NED ft, ft/s, rad, g)") for n in STATE_NAMES),
        *(f64(f"chase_{n}", f"chase {n} (NED ft, ft/s, rad, g)") for n in STATE_NAMES),
        f64("range_ft", "range chase-lead, ft"),
        f64("aspect_deg", "aspect off the lead's tail, deg"),
        Column("in_cone", "bool", "inside the extended-trail cone"),
        *(f64(f"safety_{n}", f"soft-limit {n} (> 0 = violated)") for n in SAFETY_NAMES),
        f64("reward", "reward of the transition from this step"),
        Column("terminated", "bool", "the transition ended the episode at a hard limit"),
        Column("truncated", "bool", "the transition reached the time limit"),
        Column("termination", "string", "how the episode ended, on its last row; '' before"),
    ]
    return Schema("rollouts", tuple(cols), target="rollouts")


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


def collect(profile: Profile, backbone: Backbone, path: Path, workers: int | None = None) -> int:
    """Fly and log episodes until profile.rollouts.samples rows; returns the rows written."""
    cfg = profile.rollouts
    schema = rollout_schema(backbone.latent_dim)
    workers = workers or cfg.n_workers
    batch = cfg.episodes_per_batch
    episode, rows = 0, 0
    with (
        FlightPool(profile.env, workers) as pool,
        TableWriter(path, schema) as writer,
        tqdm(total=cfg.samples, desc="rollouts", unit="sample") as bar,
    ):
        while rows < cfg.samples:
            if cfg.seed + episode + batch > HELD_OUT_SEED:
                raise StageError(f"rollout seeds would reach the held-out seeds ({HELD_OUT_SEED})")
            sorties = [
                Sortie(seed=cfg.seed + e, backbone=backbone, noise=cfg.action_noise, episode=e)
                for e in range(episode, episode + batch)
            ]
            frames = []
            for flight in pool.map(sorties):
                if rows >= cfg.samples:
                    break
                frames.append(episode_frame(flight))
                rows += len(frames[-1])
                bar.update(len(frames[-1]))
            writer.write(pd.concat(frames, ignore_index=True))
            episode += batch
    return rows


def read_rollouts(path: Path | str, columns: list[str] | None = None) -> pd.DataFrame:
    """rollouts.parquet, checked against its schema (the latent width read from the file)."""
    path = require(path, "rollouts")
    try:
        names = pq.read_schema(path).names
    except (pa.ArrowException, OSError) as err:
        raise ArtifactError(f"{path}: not a complete parquet file ({type(err).__name__})") from None
    latent_dim = sum(n.startswith("z_") for n in names)
    if latent_dim == 0:
        raise ArtifactError(f"{path}: missing column 'z_0' (remake it: make rollouts)")
    return read_table(path, rollout_schema(latent_dim), columns)


def run(profile: Profile, data: Path) -> None:
    policy = require(data / "expert" / "policy.zip", "expert")
    backbone = Backbone.load(policy)
    write_config(profile, data / "rollouts.json")
    start = time.perf_counter()
    rows = collect(profile, backbone, data / "rollouts.parquet")
    seconds = time.perf_counter() - start
    print(
        f"rollouts: {rows} samples in {seconds:.1f} s ({rows / seconds:.0f} samples/s, "
        f"{profile.rollouts.n_workers} workers) -> {data / 'rollouts.parquet'}"
    )


def main(argv: list[str] | None = None) -> None:
    profile, data, _ = parse_stage_args(__doc__.splitlines()[0], argv)
    run_stage("rollouts", lambda: run(profile, data), data)


if __name__ == "__main__":
    main()
