"""Stage `ccwnet`: train CCW-Net for every head x regime x seed (`make ccwnet`).

Inputs: rollouts.parquet (the frozen latent Z, the observations X as covariates, the expert's
action Y), labels.parquet (the treatment: Lead?, Climb?; the split) and donors/ (the folds and
donor pools every run shares, from stage `donors`). Each head and seed warms up once
(imitation and concept losses, which never read lambda_align) into
<data>/ccwnet/warmup/<head>-s<seed>/checkpoints/, and both regimes go on from that state: what
two runs from scratch would give, at half the warm-up time. Each run trains on the train split
and logs per-epoch metrics on the validation split, into <data>/ccwnet/<head>-<regime>-s<seed>/:
model.pt (the weights of the epoch TrainConfig.keep selects, with config, spec and identity: the
run and the SHA-256 of the rollouts and labels it learnt), checkpoints, history.parquet (the
warm-up's epochs first) and config.json.
runs.parquet lists the runs; config.json is the stage's provenance record. The folder is built
beside data/ccwnet and replaces it whole when every run is done.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ccwnet import Dataset, Donors, NoOverlapError, TrainConfig, Trainer, held_out_metrics
from pipeline.artifacts import atomic_path, read_table, staged_folder, write_table
from pipeline.cli import StageError, stage_main
from pipeline.cluster import connect, fan_out
from pipeline.concepts import SPEC
from pipeline.config import Profile
from pipeline.donor_tables import splits_and_donors
from pipeline.provenance import read_record, status, write_record
from pipeline.run_tables import RUNS_SCHEMA, history_schema
from pipeline.tables import RunKey

__all__ = ["main"]

_TEST_METRICS = ("mse", *(f"acc_{p}" for p in SPEC.pair_names),
                 *(f"acc_all_{p}" for p in SPEC.pair_names), "alignment", "phi_mu")  # fmt: skip


Inputs = tuple[dict[str, Dataset], Donors]
"""What a worker holds: the splits and the donors every run shares."""


def _warm_up(inputs: Inputs, job: tuple[Path, str, TrainConfig]) -> dict[str, Any]:
    """The warm-up of one head and seed, shared by both regimes (it never reads lambda_align):
    its checkpoints under warmup/<head>-s<seed>/, its state returned for the runs to go on from."""
    import torch

    torch.set_num_threads(1)
    splits, donors = inputs
    staged, name, cfg = job
    folder = staged / "warmup" / name / "checkpoints"
    trainer = Trainer(SPEC, cfg, splits["train"], splits["val"], checkpoint_dir=folder, donors=donors)
    trainer.fit(until=cfg.warmup_epochs)
    trainer.save(folder / f"epoch{cfg.warmup_epochs:03d}.pt")  # where both regimes go on from
    return trainer.warm_state()


def _warm_name(cfg: TrainConfig) -> str:
    return f"{cfg.head}-s{cfg.seed}"


def _train_one(
    inputs: Inputs, job: tuple[Path, RunKey, TrainConfig, dict[str, Any], dict[str, Any]]
) -> dict[str, Any]:
    """One run, on from its warm-up, into its folder under the stage's staging folder; returns
    its row of runs.parquet. identity: what the model file says it is (its run, the data it
    learnt)."""
    import torch

    torch.set_num_threads(1)
    splits, donors = inputs
    staged, key, cfg, identity, warm = job
    folder = staged / key.name
    start = time.perf_counter()
    trainer = Trainer(SPEC, cfg, splits["train"], splits["val"], checkpoint_dir=folder / "checkpoints",
                      donors=donors)  # fmt: skip
    trainer.restore(warm)
    history = pd.DataFrame(trainer.fit())
    schema = history_schema()
    for col in schema.columns:
        if col.name not in history:
            history[col.name] = np.nan
    write_table(history[schema.names], folder / "history.parquet", schema)
    with atomic_path(folder / "config.json") as tmp:
        tmp.write_text(json.dumps({"run": key.name, "train": asdict(cfg)}, indent=2) + "\n")
    trainer.save(folder / "model.pt", {**identity, **key._asdict(), "run": key.name})
    seconds = time.perf_counter() - start
    test = held_out_metrics(trainer.model, cfg, splits["train"], splits["test"], pool=donors.test)
    kept = history.iloc[trainer.selected_epoch]
    return {**key._asdict(), "lambda_align": cfg.lambda_align,
            "path": str(Path("ccwnet") / key.name), "epoch": int(kept["epoch"]),
            "val_mse": float(kept["val_mse"]), "val_alignment": float(kept["val_alignment"]),
            **{f"test_{k}": float(test[k]) for k in _TEST_METRICS}, "seconds": seconds}  # fmt: skip


def trained_on(data: Path) -> dict[str, str]:
    """The SHA-256 of the rollouts and labels a model is trained on, as their records hold."""
    return {"rollouts": read_record(data, "rollouts")["outputs"]["rollouts.parquet"],
            "labels": read_record(data, "labels")["outputs"]["labels.parquet"]}  # fmt: skip


def run(profile: Profile, data: Path) -> None:
    cfg = profile.ccwnet
    splits_and_donors(data, cfg.train.pool_size)  # fail early, with a clear error, before any worker starts
    connect(cfg.workers)  # and before any training when Ray is asked for and cannot start
    identity = trained_on(data)
    with staged_folder(data / "ccwnet") as staged:
        state = {"make_state": splits_and_donors, "args": (data, cfg.train.pool_size)}
        warm_cfgs = [cfg.run_config(head, seed, 0.0) for head in cfg.heads for seed in cfg.seeds]
        jobs = []
        try:
            warm_jobs = [(staged, _warm_name(c), c) for c in warm_cfgs]
            warm = dict(zip((_warm_name(c) for c in warm_cfgs),
                            fan_out(_warm_up, warm_jobs, cfg.workers, desc="ccwnet: warm-ups",
                                    unit="warm-up", **state), strict=True))  # fmt: skip
            for head in cfg.heads:
                for regime, lam in cfg.regimes.items():
                    for seed in cfg.seeds:
                        train_cfg = cfg.run_config(head, seed, lam)
                        jobs.append((staged, RunKey(head, regime, seed), train_cfg, identity,
                                     warm[_warm_name(train_cfg)]))  # fmt: skip
            rows = list(fan_out(_train_one, jobs, cfg.workers, desc="ccwnet: runs", unit="run",
                                **state))  # fmt: skip
        except NoOverlapError as err:
            raise StageError(f"{err} (group code = Lead + 2 * Climb); fly more rollouts") from None
        table = pd.DataFrame(rows)[RUNS_SCHEMA.names]
        write_table(table, staged / "runs.parquet", RUNS_SCHEMA)
        write_record(profile, profile, data, "ccwnet", staged=staged)
    summary = table.groupby(["head", "regime"])[[f"test_{k}" for k in _TEST_METRICS]].mean()
    print(f"ccwnet: {len(table)} runs -> {data / 'ccwnet' / 'runs.parquet'}")
    print(summary.round(4).to_string())


def show(profile: Profile, data: Path) -> None:
    """Print the test-split figures of a finished stage, from runs.parquet alone."""
    print(status(profile, data, "ccwnet"))
    table = read_table(data / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    cols = [f"test_{k}" for k in _TEST_METRICS]
    grouped = table.groupby(["head", "regime"])[cols]
    mean, std = grouped.mean(), grouped.std(ddof=1)
    print(f"{data / 'ccwnet'}: {len(table)} runs, test split, mean (sd over seeds)")
    print(f"  {'head':9s} {'regime':8s} " + " ".join(f"{c[5:]:>19s}" for c in cols))
    for (head, regime), row in mean.iterrows():
        sd = std.loc[(head, regime)]
        cells = " ".join(f"{row[c]:10.4f} ({sd[c]:.4f})" for c in cols)
        print(f"  {head:9s} {regime:8s} {cells}")
    print(f"  training: {table['seconds'].sum() / 60:.1f} min of run time over all runs")


def main(argv: list[str] | None = None) -> None:
    stage_main("ccwnet", __doc__.splitlines()[0], run, show, argv)


if __name__ == "__main__":
    main()
