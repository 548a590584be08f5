"""What every stage's command line shares: --profile and --data, and one-line errors."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import pandas as pd

from pipeline.artifacts import ArtifactError, write_table
from pipeline.config import Profile, get_profile
from pipeline.tables import TIMING_SCHEMA

__all__ = ["StageError", "parse_stage_args", "run_stage"]


class StageError(Exception):
    """A user-facing failure of a stage: printed as one line, exit status 1."""


def parse_stage_args(
    description: str,
    argv: list[str] | None,
    extra: Callable[[argparse.ArgumentParser], None] | None = None,
) -> tuple[Profile, Path, argparse.Namespace]:
    """The stage's profile, its data folder (default data/<profile>) and any extra arguments."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--profile", default="default", help="smoke, default or paper")
    parser.add_argument("--data", type=Path, default=None, help="data folder (data/<profile>)")
    if extra is not None:
        extra(parser)
    args = parser.parse_args(argv)
    try:
        profile = get_profile(args.profile)
    except ValueError as err:
        parser.error(str(err))
    return profile, args.data or Path("data") / profile.name, args


def run_stage(name: str, body: Callable[[], None], data: Path | None = None) -> None:
    """Run a stage's body; known failures and Ctrl-C end it with one line and a non-zero exit.

    With data, a successful run records its wall-clock time in <data>/timings/<name>.parquet.
    """
    start = time.perf_counter()
    try:
        body()
        if data is not None:
            row = {"stage": name, "seconds": time.perf_counter() - start,
                   "finished_utc": datetime.now(UTC).isoformat(timespec="seconds")}  # fmt: skip
            write_table(pd.DataFrame([row]), data / "timings" / f"{name}.parquet", TIMING_SCHEMA)
    except (ArtifactError, StageError) as err:
        sys.exit(f"{name}: error: {err}")
    except KeyboardInterrupt:
        sys.exit(f"{name}: interrupted; outputs left as they were before the run")
