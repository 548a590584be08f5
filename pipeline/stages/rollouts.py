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
from collections.abc import Callable
from functools import partial
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from pipeline.config import Profile
from pipeline.flying.backbone import Backbone
from pipeline.flying.flights import FlightPool, Sortie, episode_frame
from pipeline.infra.artifacts import TableWriter
from pipeline.infra.cli import StageError, stage_main
from pipeline.infra.provenance import read_profile, status, write_record
from pipeline.tables.rollouts import read_rollouts, rollout_schema

__all__ = ["collect", "main"]


def collect(
    profile: Profile,
    backbone: Backbone,
    path: Path,
    workers: int | None = None,
    before_replace: Callable[[Path], None] | None = None,
) -> int:
    """Fly and log episodes until profile.rollouts.samples rows; returns the rows written.

    profile.env is the task the expert was trained on; the seeds stay below the expert's
    validation and held-out seeds. before_replace: see TableWriter.
    """
    cfg = profile.rollouts
    schema = rollout_schema(backbone.latent_dim)
    workers = workers or cfg.n_workers
    batch = cfg.episodes_per_batch
    reserved = min(profile.expert.validation_seed, profile.expert.held_out_seed)
    episode, rows = 0, 0
    with (
        FlightPool(profile.env, workers) as pool,
        TableWriter(path, schema, before_replace) as writer,
        tqdm(total=cfg.samples, desc="rollouts", unit="sample") as bar,
    ):
        while rows < cfg.samples:
            if cfg.seed + episode + batch > reserved:
                raise StageError(
                    f"rollout seeds would reach the expert's validation or held-out "
                    f"seeds ({reserved})"
                )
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


def run(profile: Profile, data: Path) -> None:
    # The task, the seeds and the network the expert stage used, as it recorded them.
    resolved = read_profile(data / "expert" / "config.json", "expert", profile, ("env", "expert"))
    backbone = Backbone.load(
        data / "expert" / "policy.zip", resolved.expert, profile.rollouts.latent_layers
    )
    start = time.perf_counter()
    # The record first, the Make target last: a stage killed in between is rerun by Make.
    record = partial(write_record, profile, resolved, data, "rollouts")
    rows = collect(
        resolved,
        backbone,
        data / "rollouts.parquet",
        before_replace=lambda tmp: record(pending={"rollouts.parquet": tmp}),
    )
    seconds = time.perf_counter() - start
    print(
        f"rollouts: {rows} samples in {seconds:.1f} s ({rows / seconds:.0f} samples/s, "
        f"{profile.rollouts.n_workers} workers) -> {data / 'rollouts.parquet'}"
    )


def show(profile: Profile, data: Path) -> None:
    """Print how the finished stage's outputs were made and what they hold."""
    print(status(profile, data, "rollouts"))
    table = read_rollouts(data / "rollouts.parquet", columns=["episode", "in_cone"])
    print(
        f"{data / 'rollouts.parquet'}: {len(table)} samples over {table['episode'].nunique()} "
        f"episodes, in-cone {table['in_cone'].mean():.3f}"
    )


def main(argv: list[str] | None = None) -> None:
    stage_main("rollouts", __doc__.splitlines()[0], run, show, argv)


if __name__ == "__main__":
    main()
