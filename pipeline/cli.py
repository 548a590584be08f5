"""What every stage's command line shares: --profile and --data, and one-line errors."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from pipeline.artifacts import ArtifactError
from pipeline.config import Profile, get_profile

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


def run_stage(name: str, body: Callable[[], None]) -> None:
    """Run a stage's body; known failures and Ctrl-C end it with one line and a non-zero exit."""
    try:
        body()
    except (ArtifactError, StageError) as err:
        sys.exit(f"{name}: error: {err}")
    except KeyboardInterrupt:
        sys.exit(f"{name}: interrupted; outputs left as they were before the run")
