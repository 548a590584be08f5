"""Stage `ccwnet`: train CCW-Net for every head x regime x seed (`make ccwnet`).

Inputs: rollouts.parquet (the frozen latent Z, the observations X as covariates, the expert's
action Y), labels.parquet (the treatment: Lead?, Climb?; the split) and donors/ (the folds and
donor pools every run shares, from stage `donors`). Every run of a head trains in one cohort
(`ccwnet.Cohort`: one stacked model, each run with its own order, clipping, references and
selection); a head's seeds are split between two cohorts where that evens the workers' shares
(CCWNetConfig.head_costs). Each head and seed warms up once (imitation and concept losses, which never read
lambda_align) into <data>/ccwnet/warmup/<head>-s<seed>/checkpoints/, and both regimes go on from
that state: what two runs from scratch would give, at half the warm-up time. Each run trains on the train split
and logs per-epoch metrics on the validation split, into <data>/ccwnet/<head>-<regime>-s<seed>/:
model.pt (the weights of the epoch TrainConfig.keep selects, with config, spec and identity: the
run and the SHA-256 of the rollouts and labels it learnt), checkpoints, history.parquet (the
warm-up's epochs first) and config.json.
runs.parquet lists the runs; config.json is the stage's provenance record. The folder is built
beside data/ccwnet and replaces it whole when every run is done.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from ccwnet import Cohort, Dataset, TrainConfig
from ccwnet.config import checkpoint_name
from ccwnet.donors import Donors
from ccwnet.explain import held_out_metrics
from ccwnet.references import NoOverlapError
from pipeline.concepts import SPEC
from pipeline.config import CCWNetConfig, Profile
from pipeline.infra.artifacts import atomic_path, read_table, staged_folder, write_table
from pipeline.infra.cli import StageError, stage_main
from pipeline.infra.cluster import connect, fan_out
from pipeline.infra.parallel import split_longest_first
from pipeline.infra.progress import UnitBar, advance
from pipeline.infra.provenance import read_record, status, write_record
from pipeline.tables.ccwnet import RUNS_SCHEMA, history_schema
from pipeline.tables.donors import splits_and_donors
from pipeline.tables.layout import warmup_folder
from pipeline.tables.shared import RunKey

__all__ = ["main"]

_TEST_METRICS = (
    "mse",
    *(f"acc_{p}" for p in SPEC.pair_names),
    *(f"acc_all_{p}" for p in SPEC.pair_names),
    "alignment",
    "phi_mu",
)


class Inputs(NamedTuple):
    """What a worker holds."""

    splits: dict[str, Dataset]
    """The train, validation and test splits every run shares."""
    donors: Donors
    """The donors every run shares."""
    channel: Any
    """The channel of the stage's epoch bar (pipeline.infra.progress)."""


def _inputs(data: Path, pool_size: int, channel: Any) -> Inputs:
    return Inputs(*splits_and_donors(data, pool_size), channel)


class Job(NamedTuple):
    """One cohort."""

    staged: Path
    """The staging folder."""
    index: int
    """Its index (runs.parquet's cohort)."""
    head: str
    """The head."""
    runs: list[tuple[RunKey, TrainConfig]]
    """Its runs."""
    identity: dict[str, Any]
    """What their model files say they learnt from."""


def _train_cohort(inputs: Inputs, job: Job) -> list[dict[str, Any]]:
    """Some seeds' runs of one head as one cohort: each seed warms up once (imitation and concept
    losses, which never read lambda_align) into warmup/<head>-s<seed>/, and both regimes go on
    from that state; returns the runs' rows of runs.parquet."""
    import torch

    torch.set_num_threads(1)
    splits, donors, channel = inputs
    staged, index, head, runs, identity = job
    seeds = sorted({cfg.seed for _, cfg in runs})
    warm_cfgs = [dataclasses.replace(runs[0][1], seed=s, lambda_align=0.0) for s in seeds]
    warm_dirs = [staged / warmup_folder(head, s) for s in seeds]
    warm_epochs = warm_cfgs[0].warmup_epochs
    start = time.perf_counter()
    warm = Cohort(
        SPEC,
        warm_cfgs,
        splits["train"],
        splits["val"],
        donors,
        warm_dirs,
        progress=lambda epoch, rows: advance(channel, len(rows)),
    )
    warm.fit(until=warm_epochs)
    for m, folder in enumerate(warm_dirs):  # where both regimes go on from
        warm.save(m, folder / checkpoint_name(warm_epochs))
    cohort = warm.fork(
        [cfg for _, cfg in runs],
        [seeds.index(cfg.seed) for _, cfg in runs],
        [staged / key.name / "checkpoints" for key, _ in runs],
    )
    cohort.fit()
    seconds = time.perf_counter() - start
    schema = history_schema()
    rows = []
    for m, (key, cfg) in enumerate(runs):
        folder = staged / key.name
        history = pd.DataFrame(cohort.histories[m])
        for col in schema.columns:
            if col.name not in history:
                history[col.name] = np.nan
        write_table(history[schema.names], folder / "history.parquet", schema)
        with atomic_path(folder / "config.json") as tmp:
            tmp.write_text(json.dumps({"run": key.name, "train": asdict(cfg)}, indent=2) + "\n")
        cohort.save(m, folder / "model.pt", {**identity, **key._asdict(), "run": key.name})
        test = held_out_metrics(
            cohort.model(m), cfg, splits["train"], splits["test"], pool=donors.test
        )
        kept = history.iloc[cohort.selected_epochs[m]]
        rows.append(
            {
                **key._asdict(),
                "lambda_align": cfg.lambda_align,
                "path": str(Path("ccwnet") / key.name),
                "epoch": int(kept["epoch"]),
                "val_mse": float(kept["val_mse"]),
                "val_alignment": float(kept["val_alignment"]),
                **{f"test_{k}": float(test[k]) for k in _TEST_METRICS},
                "cohort": index,
                "seconds": seconds,
            }
        )
    return rows


def trained_on(data: Path) -> dict[str, str]:
    """The SHA-256 of the rollouts and labels a model is trained on, as their records hold."""
    return {
        "rollouts": read_record(data, "rollouts")["outputs"]["rollouts.parquet"],
        "labels": read_record(data, "labels")["outputs"]["labels.parquet"],
    }


def _jobs(profile: Profile, staged: Path, identity: dict[str, Any]) -> list[Job]:
    """The cohorts, longest first: each some seeds of one head, both regimes (baselines first),
    the heads' seeds split where that shortens the stage on cfg.workers processes."""
    cfg = profile.ccwnet
    costs = dict(cfg.head_costs)
    groups = [(head, cfg.seeds, costs.get(head, 1.0)) for head in cfg.heads]
    return [
        Job(
            staged,
            i,
            head,
            [
                (RunKey(head, regime, seed), cfg.run_config(head, seed, lam))
                for regime, lam in cfg.regimes.items()
                for seed in seeds
            ],
            identity,
        )
        for i, (head, seeds) in enumerate(split_longest_first(groups, cfg.workers))
    ]


def _in_order(rows: list[dict[str, Any]], cfg: CCWNetConfig) -> list[dict[str, Any]]:
    """runs.parquet's rows head by head, then regime, then seed, however the cohorts ran."""
    rank = {
        (h, r, s): i
        for i, (h, r, s) in enumerate(itertools.product(cfg.heads, cfg.regimes, cfg.seeds))
    }
    return sorted(rows, key=lambda row: rank[(row["head"], row["regime"], row["seed"])])


def run(profile: Profile, data: Path) -> None:
    cfg = profile.ccwnet
    splits_and_donors(
        data, cfg.train.pool_size
    )  # fail early, with a clear error, before any worker starts
    connect(cfg.workers)  # and before any training when Ray is asked for and cannot start
    identity = trained_on(data)
    with staged_folder(data / "ccwnet") as staged:
        jobs = _jobs(profile, staged, identity)
        # The bar counts member-epochs: each seed's warm-up once, then every run's aligning epochs.
        train = cfg.train
        aligning = train.epochs - train.warmup_epochs
        total = (
            len(cfg.heads) * len(cfg.seeds) * (train.warmup_epochs + len(cfg.regimes) * aligning)
        )
        try:
            with UnitBar(total, "ccwnet: member-epochs", "epoch") as bar:
                rows = [
                    row
                    for cohort_rows in fan_out(
                        _train_cohort,
                        jobs,
                        cfg.workers,
                        desc="ccwnet: cohorts",
                        unit="cohort",
                        make_state=_inputs,
                        args=(data, cfg.train.pool_size, bar.channel),
                    )
                    for row in cohort_rows
                ]
        except NoOverlapError as err:
            raise StageError(f"{err} (group code = Lead + 2 * Climb); fly more rollouts") from None
        table = pd.DataFrame(_in_order(rows, cfg))[RUNS_SCHEMA.names]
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
    per_cohort = table.groupby("cohort")["seconds"].first()
    print(
        f"  training: {per_cohort.sum() / 60:.1f} min of cohort time over {len(per_cohort)} cohorts"
    )


def main(argv: list[str] | None = None) -> None:
    stage_main("ccwnet", __doc__.splitlines()[0], run, show, argv)


if __name__ == "__main__":
    main()
