"""The donors stage's tables: the shared folds and donor pools as parquet, and back.

donors/donors.parquet has one row per query: its split, its row in that split, its fold (train
rows; -1 for validation and test) and, per concept pair and swap (single: the pair alone, both:
the joint swap), `pool_size` donor columns holding row numbers of the train split. A train
row's donors come from the other fold, a validation row's from fold 0, a test row's from every
complete train row. donors/overlap.parquet holds the overlap diagnostics of each query set;
donors/inputs.json the SHA-256 of the rollouts and labels they were matched on.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import torch

from ccwnet import Dataset
from ccwnet.donors import Donors
from ccwnet.references import DIAGNOSTICS, DonorPool
from pipeline.concepts import SPEC
from pipeline.infra.artifacts import (
    ArtifactError,
    Column,
    Schema,
    atomic_path,
    read_table,
    reading,
    write_table,
)
from pipeline.infra.provenance import read_record
from pipeline.tables.shared import SPLITS
from pipeline.tables.splits import load_split

__all__ = [
    "OVERLAP_SCHEMA",
    "donor_columns",
    "donors_schema",
    "matched_on",
    "read_donors",
    "splits_and_donors",
    "write_donors",
]

SWAPS = ("single", "both")
"""single: donors for swapping one pair's blocks (IE_j); both: independent donors per pair for
swapping every pair at once (TE)."""


def donor_columns(pair: str, swap: str, pool_size: int) -> list[str]:
    """The donor columns of one pair and swap: <swap>_<pair>_00 ... in draw order."""
    return [f"{swap}_{pair}_{k:02d}" for k in range(pool_size)]


def donors_schema(pool_size: int) -> Schema:
    """Columns of donors/donors.parquet for pools of pool_size donors."""
    cols = [
        Column("split", "string", "the query's split", values=SPLITS),
        Column("row", "int64", "the query's row number within its split (rollout order)"),
        Column("fold", "int32", "train rows: the cross-fitting fold (0, 1); others: -1"),
    ]
    for pair in SPEC.pair_names:
        for swap in SWAPS:
            cols += [
                Column(c, "int32", f"a {swap}-swap donor for pair {pair}: a train-split row")
                for c in donor_columns(pair, swap, pool_size)
            ]
    return Schema("donors", tuple(cols), target="donors", nonempty=True)


OVERLAP_SCHEMA = Schema(
    "donors/overlap",
    (
        Column("split", "string", "the queries' split", values=SPLITS),
        Column("fold", "int32", "train: the queries' fold; -1: the whole split"),
        Column("queries", "int64", "queries in the set"),
        *(
            Column(d, "float64", f"overlap diagnostic {d} (appendix D.3.3)", nullable=True)
            for d in DIAGNOSTICS
        ),
    ),
    target="donors",
)


def matched_on(data: Path) -> dict[str, str]:
    """The SHA-256 of the rollouts and labels in `data`, as their records hold them."""
    return {
        "rollouts": read_record(data, "rollouts")["outputs"]["rollouts.parquet"],
        "labels": read_record(data, "labels")["outputs"]["labels.parquet"],
    }


def _query_sets(
    donors: Donors, train: Dataset
) -> list[tuple[str, int, torch.Tensor, DonorPool, torch.Tensor]]:
    """(split, fold, query rows, pool, train rows the pool's positions index) per query set."""
    complete = torch.nonzero(train.complete).flatten()
    f0, f1 = donors.folds
    sets = [
        ("train", 0, f0, donors.train[0], f1),
        ("train", 1, f1, donors.train[1], f0),
        ("val", -1, None, donors.val, f0),
    ]
    if donors.test is not None:
        sets.append(("test", -1, None, donors.test, complete))
    return [
        (split, fold, rows if rows is not None else torch.arange(len(pool.single[0])), pool, base)
        for split, fold, rows, pool, base in sets
    ]


def splits_and_donors(data: Path, pool_size: int) -> tuple[dict[str, Dataset], Donors]:
    """The splits of `data` and the donors every run shares (what a ccwnet or evaluate worker
    holds)."""
    splits = load_split(data)
    return splits, read_donors(data, splits, pool_size)


def write_donors(donors: Donors, train: Dataset, folder: Path, sources: dict[str, str]) -> None:
    """donors.parquet, overlap.parquet and inputs.json into folder."""
    pool_size = donors.val.single[0].shape[1]
    parts, overlap = [], []
    for split, fold, rows, pool, base in _query_sets(donors, train):
        part = {
            "split": split,
            "row": rows.numpy().astype(np.int64),
            "fold": np.full(len(rows), fold, np.int32),
        }
        for p, pair in enumerate(SPEC.pair_names):
            for swap, drawn in zip(SWAPS, (pool.single[p], pool.both[p]), strict=True):
                block = base[drawn].numpy().astype(np.int32)
                part.update(zip(donor_columns(pair, swap, pool_size), block.T, strict=True))
        parts.append(pd.DataFrame(part))
        overlap.append({"split": split, "fold": fold, "queries": len(rows), **pool.diagnostics})
    write_table(
        pd.concat(parts, ignore_index=True), folder / "donors.parquet", donors_schema(pool_size)
    )
    table = pd.DataFrame(overlap).astype({"fold": np.int32, "queries": np.int64})
    write_table(table, folder / "overlap.parquet", OVERLAP_SCHEMA)
    with atomic_path(folder / "inputs.json") as tmp:
        tmp.write_text(json.dumps(sources, indent=2, sort_keys=True) + "\n")


def read_donors(data: Path, splits: dict[str, Dataset], pool_size: int) -> Donors:
    """The donors of `data`, checked against the current rollouts and labels (their SHA-256 and
    the split sizes); ArtifactError naming `make donors` if they were matched on others."""
    folder = data / "donors"
    path = folder / "donors.parquet"
    with reading(folder / "inputs.json", "donors", "donor inputs record") as inputs:
        made_on = json.loads(inputs.read_text())
    current = matched_on(data)
    for what, sha in current.items():
        if made_on.get(what) != sha:
            raise ArtifactError(
                path,
                f"was matched on other {what} than {data / what}.parquet (their SHA-256 differs)",
                "donors",
            )
    table = read_table(path, donors_schema(pool_size))
    diagnostics = read_table(folder / "overlap.parquet", OVERLAP_SCHEMA)
    train = splits["train"]
    complete = torch.nonzero(train.complete).flatten()
    sets: dict[tuple[str, int], pd.DataFrame] = {
        key: g for key, g in table.groupby(["split", "fold"])
    }
    f0 = _rows(sets, ("train", 0), path)
    f1 = _rows(sets, ("train", 1), path)
    if sorted(np.concatenate([f0, f1]).tolist()) != complete.tolist():
        raise ArtifactError(
            path, "its folds are not the complete train rows of labels.parquet", "donors"
        )
    for split in ("val", "test"):
        rows = _rows(sets, (split, -1), path)
        if not np.array_equal(rows, np.arange(len(splits[split]))):
            raise ArtifactError(
                path,
                f"has {len(rows)} {split} queries, the {split} split {len(splits[split])} rows",
                "donors",
            )
    folds = (torch.tensor(f0), torch.tensor(f1))
    bases = {
        ("train", 0): folds[1],
        ("train", 1): folds[0],
        ("val", -1): folds[0],
        ("test", -1): complete,
    }
    pools = {}
    for key, base in bases.items():
        diag = diagnostics[(diagnostics["split"] == key[0]) & (diagnostics["fold"] == key[1])]
        if len(diag) != 1:
            raise ArtifactError(
                folder / "overlap.parquet", f"has no row for {key[0]} fold {key[1]}", "donors"
            )
        pools[key] = _pool(
            sets[key],
            base,
            len(train),
            pool_size,
            {d: float(diag[d].iloc[0]) for d in DIAGNOSTICS},
            path,
        )
    del table, sets
    pa.default_memory_pool().release_unused()  # the table's buffers, back to the system
    return Donors(
        folds, (pools[("train", 0)], pools[("train", 1)]), pools[("val", -1)], pools[("test", -1)]
    )


def _rows(
    sets: dict[tuple[str, int], pd.DataFrame], key: tuple[str, int], path: Path
) -> np.ndarray:
    if key not in sets:
        raise ArtifactError(
            path,
            f"has no {key[0]} queries" + (f" of fold {key[1]}" if key[1] >= 0 else ""),
            "donors",
        )
    return sets[key]["row"].to_numpy(np.int64)


def _pool(
    group: pd.DataFrame,
    base: torch.Tensor,
    n_train: int,
    pool_size: int,
    diagnostics: dict[str, float],
    path: Path,
) -> DonorPool:
    """The pool of one query set, its train-row donors turned into positions in `base`."""
    position = np.full(n_train, -1, np.int64)
    position[base.numpy()] = np.arange(len(base))
    single, both = [], []
    for pair in SPEC.pair_names:
        for swap, out in zip(SWAPS, (single, both), strict=True):
            rows = group[donor_columns(pair, swap, pool_size)].to_numpy(np.int64)
            if rows.min(initial=0) < 0 or rows.max(initial=0) >= n_train:
                raise ArtifactError(
                    path, f"{swap}-swap donors of {pair} outside the train split", "donors"
                )
            pos = position[rows]
            if (pos < 0).any():
                raise ArtifactError(
                    path, f"{swap}-swap donors of {pair} outside their reference rows", "donors"
                )
            out.append(torch.from_numpy(pos))
    return DonorPool(tuple(single), tuple(both), diagnostics)
