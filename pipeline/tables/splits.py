"""The CCW-Net datasets of a data folder: rollouts.parquet joined to labels.parquet, per split."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from aircraft.trail_env import ACTION_NAMES, OBSERVATION_NAMES
from ccwnet import Dataset
from pipeline.concepts import LABELLED_COLUMNS, TREATMENT_COLUMNS
from pipeline.infra.artifacts import ArtifactError, read_table
from pipeline.tables.labels import LABEL_SCHEMA
from pipeline.tables.rollouts import latent_width, read_rollouts
from pipeline.tables.shared import SPLITS

__all__ = ["X_COLUMNS", "Y_COLUMNS", "load_split"]

X_COLUMNS = tuple(f"x_{n}" for n in OBSERVATION_NAMES)
"""The covariates C: the observations the expert saw."""
Y_COLUMNS = tuple(f"y_{n}" for n in ACTION_NAMES)
"""The expert's own action Y."""


def load_split(data: Path) -> dict[str, Dataset]:
    """train / val / test Datasets (latent Z, covariates X, treatment, action Y, labelled pairs),
    read a few columns at a time (see _COLUMNS_PER_READ)."""
    path = data / "rollouts.parquet"
    z_cols = [f"z_{i}" for i in range(latent_width(path))]
    keys = ["episode", "step"]
    order = read_rollouts(path, keys)
    labels = read_table(data / "labels.parquet", LABEL_SCHEMA)
    if len(labels) != len(order) or not labels[keys].equals(order[keys]):
        raise ArtifactError(data / "labels.parquet", "rows do not match rollouts.parquet", "labels")
    rows = {split: (labels["split"] == split).to_numpy() for split in SPLITS}
    matrices = {split: {} for split in SPLITS}
    for name, columns in (("z", z_cols), ("x", X_COLUMNS), ("y", Y_COLUMNS)):
        for split, mine in rows.items():
            matrices[split][name] = torch.empty(int(mine.sum()), len(columns), dtype=torch.float32)
        for start in range(0, len(columns), _COLUMNS_PER_READ):
            part = list(columns[start : start + _COLUMNS_PER_READ])
            frame = read_rollouts(path, part)
            for split, mine in rows.items():
                for i, col in enumerate(part, start):
                    matrices[split][name].numpy()[:, i] = frame[col].to_numpy()[mine]
            del frame
            pa.default_memory_pool().release_unused()  # the part's buffers, back to the system
    # Row-major, as the matrices: a frame's to_numpy() is column-major, whose rows a minibatch
    # gathers slowly.
    flags = lambda cols, split: torch.from_numpy(  # noqa: E731
        np.ascontiguousarray(labels.loc[rows[split], list(cols)].to_numpy(bool))
    )
    return {
        split: Dataset(
            m["z"], m["x"], flags(TREATMENT_COLUMNS, split), m["y"], flags(LABELLED_COLUMNS, split)
        )
        for split, m in matrices.items()
    }


_COLUMNS_PER_READ = 64
"""Columns of rollouts.parquet read at once: the splits are written a part at a time, so that
loading holds the splits and one part, not the table twice over (docs/results.md, "Measured
design choices")."""
