"""The CCW-Net datasets of a data folder: rollouts.parquet joined to labels.parquet, per split."""

from __future__ import annotations

from pathlib import Path

from aircraft.trail_env import ACTION_NAMES, OBSERVATION_NAMES
from ccwnet import Dataset
from pipeline.artifacts import ArtifactError, read_table
from pipeline.concepts import LABELLED_COLUMNS, TREATMENT_COLUMNS
from pipeline.label_tables import LABEL_SCHEMA
from pipeline.tables import SPLITS, read_rollouts

__all__ = ["X_COLUMNS", "Y_COLUMNS", "load_split"]

X_COLUMNS = tuple(f"x_{n}" for n in OBSERVATION_NAMES)
"""The covariates C: the observations the expert saw."""
Y_COLUMNS = tuple(f"y_{n}" for n in ACTION_NAMES)
"""The expert's own action Y."""


def load_split(data: Path) -> dict[str, Dataset]:
    """train / val / test Datasets (latent Z, covariates X, treatment, action Y, labelled pairs)."""
    rollouts = read_rollouts(data / "rollouts.parquet")
    z_cols = [c for c in rollouts.columns if c.startswith("z_")]
    labels = read_table(data / "labels.parquet", LABEL_SCHEMA)
    keys = ["episode", "step"]
    if len(labels) != len(rollouts) or not labels[keys].equals(rollouts[keys]):
        raise ArtifactError(data / "labels.parquet", "rows do not match rollouts.parquet", "labels")
    out = {}
    for split in SPLITS:
        rows = (labels["split"] == split).to_numpy()
        out[split] = Dataset.from_numpy(
            rollouts.loc[rows, z_cols].to_numpy(),
            rollouts.loc[rows, list(X_COLUMNS)].to_numpy(),
            labels.loc[rows, list(TREATMENT_COLUMNS)].to_numpy(),
            rollouts.loc[rows, list(Y_COLUMNS)].to_numpy(),
            labelled=labels.loc[rows, list(LABELLED_COLUMNS)].to_numpy(),
        )
    return out
