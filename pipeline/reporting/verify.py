"""`make verify`: every artifact of a profile against the SHA-256 its stage's record holds.

Make trusts file times; a file changed after its stage finished (truncated, edited, copied over
with its time kept) is current for Make and wrong for every stage after it. This reads each
stage's record, hashes each output it lists, and holds the record to what the stage leaves
(pipeline.tables.layout: every run's model, history and checkpoints, every report figure): it names
every file that is missing, differs from its hash, is left by the stage but not listed, or lies
in the stage's folder unlisted, with the command that remakes it, marking that stage out of
date so that the command really reruns it. A folder with nothing made fails too. `make all`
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
from pipeline.infra.graph import STAGES, Stage
from pipeline.infra.lock import FolderInUse, writing
from pipeline.infra.provenance import (
    check_folder,
    invalidate,
    output_problems,
    read_profile,
    read_record,
)
from pipeline.profiles import profile_from
from pipeline.tables.layout import Declared, declared

__all__ = ["Finding", "main", "verify"]


@dataclass(frozen=True)
class Finding:
    """What verify found of one stage: how many files matched, and each problem as a line."""

    stage: str
    made: bool
    matched: int
    problems: tuple[str, ...]


def _on_disk(data: Path, spec: Stage) -> set[str]:
    """The files in the stage's folder (a stage that writes one folder), dot-files aside."""
    if len(spec.outputs) != 1 or not (data / spec.outputs[0]).is_dir():
        return set()
    folder = data / spec.outputs[0]
    return {
        p.relative_to(data).as_posix()
        for p in folder.rglob("*")
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(folder).parts)
    } - {spec.record}


def _unreadable(data: Path, spec: Stage, remake: str) -> Finding | None:
    """The finding for a stage without a readable record, or None when it has one."""
    if not (data / spec.record).is_file():
        there = [p for p in (spec.target, *sorted(_on_disk(data, spec))) if (data / p).is_file()]
        if there:
            return Finding(
                spec.name,
                True,
                0,
                (
                    f"{data / spec.record}: not found, though {there[0]} is there (remake it: {remake})",
                ),
            )
        return Finding(spec.name, False, 0, ())
    return None


def _check_stage(profile: Profile, data: Path, stage: str) -> Finding:
    spec = STAGES[stage]
    remake = remake_command(stage, profile, data)
    unreadable = _unreadable(data, spec, remake)
    if unreadable is not None:
        return unreadable
    try:
        record = read_record(data, stage)
        must = declared(_made_with(profile, data, stage), stage)
    except ArtifactError as err:
        return Finding(stage, True, 0, (err.line(remake),))
    listed, differ = set(record["outputs"]), output_problems(data, stage, record)
    problems = [*differ, *_undeclared(data, spec, listed, must)]
    return Finding(stage, True, len(listed) - len(differ), tuple(p.line(remake) for p in problems))


def _made_with(profile: Profile, data: Path, stage: str) -> Profile:
    """The settings the stage's files depend on, as its record holds them (ccwnet's runs and
    epochs; the other stages' files are the same under any settings)."""
    if stage != "ccwnet":
        return profile
    return read_profile(data / STAGES[stage].record, stage, profile, ("ccwnet",))


def _undeclared(data: Path, spec: Stage, listed: set[str], must: Declared) -> list[ArtifactError]:
    """Where the record and the folder differ from what the stage leaves: a file it leaves that
    its record does not list, one the record lists that the stage never writes, and a file in
    its folder that the record does not list."""
    found, record = [], spec.record
    for rel in sorted(must.required - listed):
        gone = "" if (data / rel).is_file() else " (and it is not there)"
        found.append(
            ArtifactError(
                data / rel, f"{spec.name} leaves it, but {record} does not list it{gone}", spec.name
            )
        )
    for rel in sorted(listed - must.allowed):
        found.append(
            ArtifactError(
                data / rel, f"listed in {record}, but {spec.name} never writes it", spec.name
            )
        )
    for rel in sorted(_on_disk(data, spec) - listed):
        found.append(
            ArtifactError(
                data / rel, f"not part of {spec.name}: {record} does not list it", spec.name
            )
        )
    return found


def verify(profile: Profile, data: Path) -> list[Finding]:
    """Every stage's outputs against its record and what it must leave; a stage with a problem
    is marked out of date (ArtifactError if the folder holds another profile's data)."""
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
        if not data.is_dir():
            sys.exit(f"verify: error: {data}: nothing made yet ({_make_all(profile, data)})")
        with writing(data, "verify"):  # it dates the stamps of what it finds wrong forward
            findings = verify(profile, data)
    except (ValueError, ArtifactError, FolderInUse) as err:
        sys.exit(f"verify: error: {err}")
    except OSError as err:  # a folder it may not write its lock or stamps into
        sys.exit(f"verify: error: {err.filename or data}: {err.strerror or err}")
    problems = [p for f in findings for p in f.problems]
    if not args.quiet:
        for f in findings:
            state = (
                f"{f.matched} file{'s' * (f.matched != 1)} as recorded"
                if f.made
                else "not made yet"
            ) + (f", {len(f.problems)} problem{'s' * (len(f.problems) != 1)}" if f.problems else "")
            print(f"verify: {f.stage}: {state}")
    for line in problems:
        print(f"verify: error: {line}", file=sys.stderr)
    if problems:
        sys.exit(1)
    if not any(f.made for f in findings):
        sys.exit(f"verify: error: {data}: nothing made yet ({_make_all(profile, data)})")
    if not args.quiet:
        made = sum(f.matched for f in findings)
        print(
            f"verify: {data}: all {made} files of the made stages are as their records say, and "
            f"each stage's record lists every file it leaves"
        )


def _make_all(profile: Profile, data: Path) -> str:
    return f"make it: {remake_command('all', profile, data)}"


if __name__ == "__main__":
    main()
