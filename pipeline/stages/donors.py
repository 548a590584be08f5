"""Stage `donors`: the cross-fitting folds and donor pools every CCW-Net run shares (`make donors`).

Matching reads covariates and treatments only, never a model, so it is done once per dataset
rather than once per run: the complete train rows (every pair labelled) are halved into two
folds at random (`ccwnet.donor_seed`), and for every query and concept pair `pool_size` donors
are drawn from the kernel over the target group (the query's group with that pair flipped),
once for swapping the pair alone and once, independently, for the joint swap. Train rows are
matched against the other fold, validation rows against fold 0, test rows against every
complete train row (the references of the held-out estimates). `ccwnet` and `evaluate` read
the pools and refuse them if they were matched on other rollouts or labels.

Outputs: <data>/donors/donors.parquet, overlap.parquet (the diagnostics of each query set),
inputs.json (the SHA-256 of the rollouts and labels matched on) and config.json (provenance).
"""

from __future__ import annotations

import time
from pathlib import Path

from ccwnet.donors import build_donors
from ccwnet.references import NoOverlapError
from pipeline.config import Profile
from pipeline.infra.artifacts import read_table, staged_folder
from pipeline.infra.cli import StageError, stage_main
from pipeline.infra.provenance import status, write_record
from pipeline.tables.donors import OVERLAP_SCHEMA, matched_on, write_donors
from pipeline.tables.splits import load_split

__all__ = ["main"]


def run(profile: Profile, data: Path) -> None:
    import torch

    torch.set_num_threads(max(1, profile.ccwnet.workers))  # the only work running: use the cores
    cfg = profile.matching
    splits = load_split(data)
    sources = matched_on(data)
    start = time.perf_counter()
    try:
        donors = build_donors(
            splits["train"],
            splits["val"],
            splits["test"],
            cfg.caliper,
            cfg.tau,
            cfg.pool_size,
            cfg.seed,
        )
    except NoOverlapError as err:
        raise StageError(f"{err} (group code = Lead + 2 * Climb); fly more rollouts") from None
    with staged_folder(data / "donors") as staged:
        write_donors(donors, splits["train"], staged, sources)
        write_record(profile, profile, data, "donors", staged=staged)
    queries = len(donors.folds[0]) + len(donors.folds[1]) + len(splits["val"]) + len(splits["test"])
    print(
        f"donors: {queries} queries x {cfg.pool_size} donors per pair and swap in "
        f"{time.perf_counter() - start:.1f} s -> {data / 'donors' / 'donors.parquet'}"
    )


def show(profile: Profile, data: Path) -> None:
    """Print the overlap diagnostics of each query set."""
    print(status(profile, data, "donors"))
    print(
        read_table(data / "donors" / "overlap.parquet", OVERLAP_SCHEMA)
        .round(4)
        .to_string(index=False)
    )


def main(argv: list[str] | None = None) -> None:
    stage_main("donors", __doc__.splitlines()[0], run, show, argv)


if __name__ == "__main__":
    main()
