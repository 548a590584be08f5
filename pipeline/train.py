"""Stage `ccwnet`: train CCW-Net for every head x regime x seed (`make ccwnet`).

Inputs: rollouts.parquet (the frozen latent Z, the observations X as covariates, the expert's
action Y) and labels.parquet (the treatment: Lead?, Climb?; the split). Each run trains on the
train split and logs per-epoch metrics on the validation split, into
<data>/ccwnet/<head>-<regime>-s<seed>/: model.pt (weights with config and spec), checkpoints,
history.parquet and config.json. runs.parquet, written last, lists the runs.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from aircraft.trail_env import OBSERVATION_NAMES
from ccwnet import ConceptSpec
from ccwnet.mediation import DIAGNOSTICS, NoOverlapError
from ccwnet.train import Dataset, TrainConfig, Trainer, held_out_metrics
from pipeline.artifacts import ArtifactError, Column, Schema, atomic_path, read_table, write_table
from pipeline.cli import StageError, parse_stage_args, run_stage
from pipeline.config import Profile, write_config
from pipeline.label import LABEL_SCHEMA
from pipeline.parallel import imap_jobs
from pipeline.rollout import ACTION_NAMES, read_rollouts

__all__ = ["SPEC", "history_schema", "load_split", "main", "run_name"]

SPEC = ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive")))
"""The trail concepts: treatment = (concept_lead, concept_climb)."""


def history_schema() -> Schema:
    """Columns of each run's history.parquet (alignment columns are NaN during warm-up)."""
    f = lambda name, doc: Column(name, "float64", doc, nullable=True)  # noqa: E731
    pairs = [f"{a}_{b}" for a, b in SPEC.pairs]
    cols = [
        Column("epoch", "int64", "epoch index"),
        Column("aligning", "bool", "alignment phase (after warm-up)"),
        Column("train_mse", "float64", "train imitation MSE"),
        f("train_align_loss", "mean masked alignment loss (NaN when not in the loss)"),
        Column("val_mse", "float64", "validation imitation MSE"),
        *(Column(f"val_acc_{p}", "float64", f"validation accuracy of pair {p}") for p in pairs),
        f("val_alignment", "validation mean active cos(Da_j, IE_j)"),
        *(f(f"val_cos_{n}", f"validation cos for concept {n} where active") for n in SPEC.names),
        f("val_phi_mu", "validation mean interaction share"),
        *(f(f"val_{d}", f"validation overlap diagnostic {d}") for d in DIAGNOSTICS),
        *(f(f"overlap_{d}", f"training-target overlap diagnostic {d}") for d in DIAGNOSTICS),
        f("train_phi_mu", "mean interaction share of the training targets"),
        Column("seconds", "float64", "wall-clock seconds of the epoch"),
    ]
    return Schema("ccwnet/history", tuple(cols), target="ccwnet")


RUNS_SCHEMA = Schema(
    "ccwnet/runs",
    (
        Column("head", "string", "cbm, capsule or attention"),
        Column("regime", "string", "baseline or causal"),
        Column("seed", "int64", "run seed"),
        Column("lambda_align", "float64", "alignment weight after warm-up"),
        Column("path", "string", "run folder, relative to the data folder"),
        Column("val_mse", "float64", "final validation MSE"),
        Column("val_alignment", "float64", "final validation mean active alignment"),
        Column("test_mse", "float64", "test imitation MSE"),
        Column("test_acc_Lead_Lag", "float64", "test accuracy of the Lead/Lag pair"),
        Column("test_acc_Climb_Dive", "float64", "test accuracy of the Climb/Dive pair"),
        Column("test_alignment", "float64", "test mean active cos(Da_j, IE_j), training references"),
        Column("test_phi_mu", "float64", "test mean interaction share"),
        Column("seconds", "float64", "training wall-clock seconds"),
    ),
    target="ccwnet",
)


def run_name(head: str, regime: str, seed: int) -> str:
    return f"{head}-{regime}-s{seed}"


def load_split(data: Path) -> dict[str, Dataset]:
    """train / val / test Datasets from rollouts.parquet and labels.parquet."""
    x_cols = [f"x_{n}" for n in OBSERVATION_NAMES]
    rollouts = read_rollouts(data / "rollouts.parquet")
    z_cols = [c for c in rollouts.columns if c.startswith("z_")]
    labels = read_table(data / "labels.parquet", LABEL_SCHEMA)
    keys = ["episode", "step"]
    if len(labels) != len(rollouts) or not labels[keys].equals(rollouts[keys]):
        raise ArtifactError(
            f"{data / 'labels.parquet'}: rows do not match rollouts.parquet (remake it: make labels)"
        )
    out = {}
    for split in ("train", "val", "test"):
        rows = (labels["split"] == split).to_numpy()
        out[split] = Dataset.from_numpy(
            rollouts.loc[rows, z_cols].to_numpy(),
            rollouts.loc[rows, x_cols].to_numpy(),
            labels.loc[rows, ["concept_lead", "concept_climb"]].to_numpy(),
            rollouts.loc[rows, [f"y_{n}" for n in ACTION_NAMES]].to_numpy(),
        )
    return out


def _train_one(job: tuple[Path, str, TrainConfig]) -> dict[str, Any]:
    """One run into its folder; returns its row of runs.parquet."""
    import torch

    torch.set_num_threads(1)
    data, name, cfg = job
    splits = load_split(data)
    folder = data / "ccwnet" / name
    start = time.perf_counter()
    trainer = Trainer(SPEC, cfg, splits["train"], splits["val"], checkpoint_dir=folder / "checkpoints")
    history = pd.DataFrame(trainer.fit())
    schema = history_schema()
    for col in schema.columns:
        if col.name not in history:
            history[col.name] = np.nan
    write_table(history[schema.names], folder / "history.parquet", schema)
    with atomic_path(folder / "config.json") as tmp:
        tmp.write_text(json.dumps({"run": name, "train": asdict(cfg)}, indent=2) + "\n")
    trainer.save(folder / "model.pt")
    seconds = time.perf_counter() - start
    test = held_out_metrics(trainer.model, cfg, splits["train"], splits["test"])
    last = history.iloc[-1]
    return {"path": str(Path("ccwnet") / name), "val_mse": float(last["val_mse"]),
            "val_alignment": float(last["val_alignment"]),
            **{f"test_{k}": float(test[k]) for k in ("mse", "acc_Lead_Lag", "acc_Climb_Dive",
                                                      "alignment", "phi_mu")},
            "seconds": seconds}  # fmt: skip


def run(profile: Profile, data: Path) -> None:
    cfg = profile.ccwnet
    load_split(data)  # fail early, with a clear error, before any worker starts
    write_config(profile, data / "ccwnet" / "config.json")
    jobs, meta = [], []
    for head in cfg.heads:
        for regime, lam in cfg.regimes.items():
            for seed in cfg.seeds:
                train_cfg = replace(cfg.train, head=head, seed=seed, lambda_align=lam)
                jobs.append((data, run_name(head, regime, seed), train_cfg))
                meta.append({"head": head, "regime": regime, "seed": seed, "lambda_align": lam})
    try:
        rows = list(imap_jobs(_train_one, jobs, cfg.workers, desc="ccwnet", unit="run"))
    except NoOverlapError as err:
        raise StageError(f"{err} (group code = Lead + 2 * Climb); fly more rollouts") from None
    table = pd.DataFrame([{**m, **r} for m, r in zip(meta, rows, strict=True)])
    write_table(table, data / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    summary = table.groupby(["head", "regime"])[
        ["test_mse", "test_acc_Lead_Lag", "test_acc_Climb_Dive", "test_alignment", "test_phi_mu"]
    ].mean()
    print(f"ccwnet: {len(table)} runs -> {data / 'ccwnet' / 'runs.parquet'}")
    print(summary.round(4).to_string())


def show(data: Path) -> None:
    """Print the test-split figures of a finished stage, from runs.parquet alone."""
    table = read_table(data / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    cols = ["test_mse", "test_acc_Lead_Lag", "test_acc_Climb_Dive", "test_alignment", "test_phi_mu"]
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
    profile, data, args = parse_stage_args(
        __doc__.splitlines()[0],
        argv,
        lambda p: p.add_argument("--show", action="store_true", help="print the saved figures"),
    )
    if args.show:
        run_stage("ccwnet", lambda: show(data))
    else:
        run_stage("ccwnet", lambda: run(profile, data), data)


if __name__ == "__main__":
    main()
