"""Stage `ccwnet`'s tables: one row per run, and each run's per-epoch history (data/README.md)."""

from __future__ import annotations

from ccwnet import HEADS
from ccwnet.references import DIAGNOSTICS
from pipeline.concepts import SPEC
from pipeline.config import REGIMES
from pipeline.infra.artifacts import Column, Schema

__all__ = ["RUNS_SCHEMA", "history_schema"]

RUNS_SCHEMA = Schema(
    "ccwnet/runs",
    (
        Column("head", "string", "cbm, capsule or attention", values=HEADS),
        Column("regime", "string", "baseline or causal", values=REGIMES),
        Column("seed", "int64", "run seed"),
        Column("lambda_align", "float64", "alignment weight after warm-up"),
        Column("path", "string", "run folder, relative to the data folder"),
        Column("epoch", "int64", "the epoch whose weights model.pt holds (TrainConfig.keep)"),
        Column("val_mse", "float64", "validation MSE at that epoch"),
        Column("val_alignment", "float64", "validation mean active alignment at that epoch"),
        Column("test_mse", "float64", "test imitation MSE"),
        *(
            Column(
                f"test_acc_{p}",
                "float64",
                f"test accuracy of the {p} pair, rows where it is labelled",
            )
            for p in SPEC.pair_names
        ),
        *(
            Column(
                f"test_acc_all_{p}",
                "float64",
                f"test accuracy of the {p} pair, all rows (sign rule)",
            )
            for p in SPEC.pair_names
        ),
        Column(
            "test_alignment", "float64", "test mean active cos(Da_j, IE_j), training references"
        ),
        Column("test_phi_mu", "float64", "test mean interaction share"),
        Column("cohort", "int64", "the cohort the run trained in (one process, one stacked model)"),
        Column(
            "seconds", "float64", "wall-clock seconds of the run's cohort (all its runs together)"
        ),
    ),
    target="ccwnet",
    nonempty=True,
    key=("head", "regime", "seed"),
)


def history_schema() -> Schema:
    """Columns of each run's history.parquet (alignment columns are NaN during warm-up, and
    on a baseline's aligning epochs between its estimates: TrainConfig.baseline_alignment_every)."""
    f = lambda name, doc: Column(name, "float64", doc, nullable=True)  # noqa: E731
    cols = [
        Column("epoch", "int64", "epoch index"),
        Column("aligning", "bool", "alignment phase (after warm-up)"),
        Column("train_mse", "float64", "train imitation MSE"),
        f("train_align_loss", "mean masked alignment loss (NaN when not in the loss)"),
        Column("val_mse", "float64", "validation imitation MSE"),
        *(
            Column(f"val_acc_{p}", "float64", f"validation accuracy of pair {p} (labelled rows)")
            for p in SPEC.pair_names
        ),
        *(
            Column(f"val_acc_all_{p}", "float64", f"validation accuracy of pair {p}, all rows")
            for p in SPEC.pair_names
        ),
        Column("val_concept_loss", "float64", "validation concept loss"),
        f(
            "val_align_loss",
            "validation alignment loss: per row, the sum of 1 - cos over active concepts",
        ),
        Column(
            "val_objective",
            "float64",
            "validation MSE (+ lambda_align alignment loss when aligning): what keep='best' selects by",
        ),
        f("val_alignment", "validation mean active cos(Da_j, IE_j)"),
        *(f(f"val_cos_{n}", f"validation cos for concept {n} where active") for n in SPEC.names),
        f("val_phi_mu", "validation mean interaction share"),
        *(f(f"val_{d}", f"validation overlap diagnostic {d}") for d in DIAGNOSTICS),
        *(f(f"overlap_{d}", f"training-target overlap diagnostic {d}") for d in DIAGNOSTICS),
        Column(
            "seconds", "float64", "wall-clock seconds of the epoch (the cohort's: all its runs)"
        ),
        f("seconds_references", "of which: Polyak refresh and the reference models' features"),
        f("seconds_targets", "of which: the causal runs' alignment targets (aligning epochs)"),
        Column("seconds_steps", "float64", "of which: the training steps"),
        Column("seconds_validation", "float64", "of which: the validation"),
    ]
    return Schema("ccwnet/history", tuple(cols), target="ccwnet")
