"""`make verify`: every artifact of a profile against the SHA-256 its stage's record holds.

Make trusts file times; a file changed after its stage finished (truncated, edited, copied over
with its time kept) is current for Make and wrong for every stage after it. This reads each
stage's record, hashes each output it lists and names every file that differs with the command
that remakes it, marking that stage out of date so that the command really reruns it. `make all`
runs it after the pipeline (seconds on the default profile: docs/results.md).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from pipeline.config import Profile
from pipeline.infra.artifacts import ArtifactError
from pipeline.infra.cli import remake_command
from pipeline.infra.graph import STAGES
from pipeline.infra.provenance import check_folder, invalidate, output_problems, read_record
from pipeline.profiles import profile_from

__all__ = ["Finding", "main", "verify"]


@dataclass(frozen=True)
class Finding:
    """What verify found of one stage: how many files matched, and each problem as a line."""

    stage: str
    made: bool
    matched: int
    problems: tuple[str, ...]


def _check_stage(profile: Profile, data: Path, stage: str) -> Finding:
    spec = STAGES[stage]
    remake = remake_command(stage, profile, data)
    if not (data / spec.record).is_file():
        if (data / spec.target).is_file():
            return Finding(
                stage,
                True,
                0,
                (
                    f"{data / spec.record}: not found, though "
                    f"{spec.target} is there (remake it: {remake})",
                ),
            )
        return Finding(stage, False, 0, ())
    try:
        record = read_record(data, stage)
    except ArtifactError as err:
        return Finding(stage, True, 0, (err.line(remake),))
    problems = output_problems(data, stage, record)
    return Finding(
        stage, True, len(record["outputs"]) - len(problems), tuple(p.line(remake) for p in problems)
    )


def verify(profile: Profile, data: Path) -> list[Finding]:
    """Every stage's outputs against its record; a stage with a problem is marked out of date
    (ArtifactError if the folder holds another profile's data)."""
    check_folder(profile, data)
    findings = [_check_stage(profile, data, stage) for stage in STAGES]
    for f in findings:
        if f.problems:
            invalidate(data, f.stage)
    return findings


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="make verify", description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="default")
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--quiet", action="store_true", help="print problems only")
    args = parser.parse_args(argv)
    try:
        profile = profile_from(args.profile, args.set)
        data = args.data or Path("data") / profile.name
        findings = verify(profile, data)
    except (ValueError, ArtifactError) as err:
        sys.exit(f"verify: error: {err}")
    problems = [p for f in findings for p in f.problems]
    if not args.quiet:
        for f in findings:
            state = (
                f"{f.matched} file{'s' * (f.matched != 1)} as recorded"
                if f.made
                else "not made yet"
            ) + (f", {len(f.problems)} not" if f.problems else "")
            print(f"verify: {f.stage}: {state}")
    for line in problems:
        print(f"verify: error: {line}", file=sys.stderr)
    if problems:
        sys.exit(1)
    if not args.quiet:
        made = sum(f.matched for f in findings)
        print(f"verify: {data}: all {made} files of the made stages are as their records say")


if __name__ == "__main__":
    main()
