"""What made each artifact: the stamps Make depends on and the record each stage keeps.

A stage's *stamp* (`<data>/provenance/<stage>.json`) holds everything its outputs depend on
besides its input files: its resolved settings (its own part of the profile and that of every
stage upstream of it), a hash of each source module it runs and the versions of the libraries
that compute it. `python -m pipeline.infra.provenance` (run by Make before it plans) rewrites a stamp
only when that content changed, and each stage's Make target depends on its stamp, so Make
reruns exactly the stages whose inputs, settings or code changed.

A stage's *record* (its config.json, rollouts.json or labels.json) is the stamp it was made
with, the resolved profile it ran and the SHA-256 of every file it read and wrote. A stage
refuses inputs whose record names another profile or whose files no longer match their record.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib.metadata
import json
import os
import sys
import typing
from collections.abc import Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pipeline.config import Profile
from pipeline.infra.artifacts import ArtifactError, atomic_path, reading, require
from pipeline.infra.codehash import code_hashes
from pipeline.infra.graph import STAGES, Stage, stage_settings
from pipeline.infra.lock import FolderInUse, writing
from pipeline.overrides import from_dict
from pipeline.profiles import profile_from

__all__ = [
    "check_folder",
    "check_upstream",
    "digest",
    "invalidate",
    "output_problems",
    "read_profile",
    "read_record",
    "refresh",
    "stamp",
    "stamp_path",
    "status",
    "write_record",
]

LIBRARIES = ("jsbsim", "numpy", "pandas", "pyarrow", "torch", "gymnasium", "stable_baselines3")
"""Third-party libraries whose version is part of every stamp."""


# ----------------------------------------------------------------- stamps
def _libraries() -> dict[str, str]:
    out = {"python": ".".join(map(str, sys.version_info[:2]))}
    for lib in LIBRARIES:
        try:
            out[lib] = importlib.metadata.version(lib.replace("_", "-"))
        except importlib.metadata.PackageNotFoundError:
            out[lib] = "absent"
    return out


def _short(content: Any) -> str:
    text = json.dumps(content, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def stamp(profile: Profile, stage: str) -> dict[str, Any]:
    """What the stage's outputs depend on besides its input files, with short hashes."""
    wanted = stage_settings(profile, stage)
    code = code_hashes(f"pipeline.stages.{stage}")
    libraries = _libraries()
    return {
        "stage": stage,
        "profile": profile.name,
        "id": _short([wanted, code, libraries]),
        "settings_id": _short(wanted),
        "code_id": _short(code),
        "settings": wanted,
        "code": code,
        "libraries": libraries,
    }


def stamp_path(data: Path, stage: str) -> Path:
    return data / "provenance" / f"{stage}.json"


def _dumps(content: Any) -> str:
    return json.dumps(content, indent=2, sort_keys=True) + "\n"


def refresh(profile: Profile, data: Path, stages: Iterable[str] = STAGES) -> list[str]:
    """Rewrite each stage's stamp whose content changed (only those: Make reads their times);
    returns the stages whose stamp was rewritten."""
    changed = []
    for stage in stages:
        path, content = stamp_path(data, stage), stamp(profile, stage)
        text = _dumps(content)
        if not path.is_file() or path.read_text() != text:
            with atomic_path(path) as tmp:
                tmp.write_text(text)
            _date_back_if_made_with(data, stage, content["id"])
            changed.append(stage)
    return changed


def _date_back_if_made_with(data: Path, stage: str, stamp_id: str) -> None:
    """Back to a stamp the outputs were made with (a setting edited, then undone): date the
    stamp before the stage's target, so that Make does not rerun the stage for nothing."""
    target = data / STAGES[stage].target
    try:
        made_with = read_record(data, stage)["stamp"]["id"]
    except (ArtifactError, KeyError, TypeError):
        return
    if made_with == stamp_id and target.is_file():
        before = target.stat().st_mtime_ns - 1_000_000
        os.utime(stamp_path(data, stage), ns=(before, before))


def invalidate(data: Path, stage: str) -> None:
    """Mark the stage out of date for Make (its stamp newer than its outputs)."""
    path = stamp_path(data, stage)
    if path.is_file():
        os.utime(path)


# ---------------------------------------------------------------- records
def digest(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _outputs(data: Path, spec: Stage, staged: Path | None) -> tuple[list[tuple[str, Path]], Path]:
    """The stage's output files (name relative to data, where they are now) and where its
    record goes: in data, or in the staging folder that will replace its one output folder."""
    if staged is None:
        files = [(rel, data / rel) for rel in spec.outputs if (data / rel).is_file()]
        return files, data / spec.record
    (folder,) = spec.outputs
    files = [
        (f"{folder}/{p.relative_to(staged)}", p)
        for p in sorted(staged.rglob("*"))
        if p.is_file() and not p.name.startswith(".")
    ]
    return files, staged / Path(spec.record).relative_to(folder)


def write_record(
    profile: Profile,
    resolved: Profile,
    data: Path,
    stage: str,
    staged: Path | None = None,
    pending: dict[str, Path] | None = None,
) -> dict[str, Any]:
    """Write the stage's record: its stamp, the resolved profile it ran, the stamps of the
    upstream outputs it read and the SHA-256 of each of its outputs.

    Outputs are found in `staged` when the stage writes one folder through a staging folder;
    `pending` maps outputs not yet renamed into place (the Make target, written last, so that
    a stage killed before it is rerun) to their temporary files.
    """
    spec = STAGES[stage]
    files, path = _outputs(data, spec, staged)
    files = [(rel, p) for rel, p in files if rel not in (pending or {})]
    files += sorted((pending or {}).items())
    record = {
        "stage": stage,
        "made_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "stamp": stamp(profile, stage),
        "inputs": {up: read_record(data, up)["stamp"]["id"] for up in spec.upstream},
        "outputs": {rel: digest(p) for rel, p in files if rel != spec.record},
        "profile": dataclasses.asdict(resolved),
    }
    with atomic_path(path) as tmp:
        tmp.write_text(_dumps(record))
    return record


def read_record(data: Path, stage: str) -> dict[str, Any]:
    """The stage's record; ArtifactError naming the stage if it is missing or unreadable."""
    spec = STAGES[stage]
    with reading(data / spec.record, stage, "provenance record") as path:
        record = json.loads(path.read_text())
        if not isinstance(record, dict) or not {"stamp", "outputs", "profile"} <= set(record):
            raise ValueError("not a record")
    return record


def _other_profile(profile: Profile, data: Path, made: str, where: Path) -> ArtifactError:
    """A folder of another profile's data: named without a remake command (nothing in it is
    wrong, and remaking it under this profile would mix two profiles in one folder)."""
    return ArtifactError(
        where,
        f"holds the data of profile '{made}', not '{profile.name}': run "
        f"profile '{made}' on {data}, or give profile '{profile.name}' a "
        f"folder of its own (data/{profile.name} by default)",
    )


def check_folder(profile: Profile, data: Path) -> None:
    """Refuse a data folder whose stamps another profile wrote (ArtifactError without a remake
    command), before anything in it is written."""
    for path in sorted((data / "provenance").glob("*.json")):
        try:
            made = json.loads(path.read_text()).get("profile")
        except (OSError, ValueError, AttributeError):
            continue  # an unreadable stamp is rewritten by refresh
        if made is not None and made != profile.name:
            raise _other_profile(profile, data, made, path)


def check_upstream(profile: Profile, data: Path, stage: str) -> None:
    """Refuse inputs made under another profile (changing nothing) or changed since the stage
    that made them recorded them: ArtifactError naming the stage that remakes them."""
    check_folder(profile, data)
    for up in STAGES[stage].upstream:
        require(data / STAGES[up].target, up)
        record = read_record(data, up)
        made = record["stamp"].get("profile")
        path = data / STAGES[up].record
        if made != profile.name:
            raise _other_profile(profile, data, made, path)
        for source, made_from in record.get("inputs", {}).items():
            if read_record(data, source)["stamp"]["id"] != made_from:
                raise ArtifactError(
                    path,
                    f"was made from other {source} outputs than those in "
                    f"{data / STAGES[source].record}",
                    up,
                )
        for problem in output_problems(data, up, record):
            raise problem


def output_problems(data: Path, stage: str, record: dict[str, Any]) -> list[ArtifactError]:
    """Each output the stage's record lists that is missing or no longer hashes as recorded
    (an ArtifactError naming the stage that remakes it), in the record's order."""
    path, found = data / STAGES[stage].record, []
    for rel, sha in record["outputs"].items():
        file = data / rel
        if not file.is_file():
            found.append(ArtifactError(file, f"not found, though {path.name} lists it", stage))
        elif digest(file) != sha:
            found.append(
                ArtifactError(
                    file, f"is not the file {stage} wrote (its SHA-256 differs from {path})", stage
                )
            )
    return found


def status(profile: Profile, data: Path, stage: str) -> str:
    """One line: the stamp the stage's outputs were made with, whether it is current, and any
    output that is missing or edited since (each hashed against the record)."""
    record = read_record(data, stage)
    made, now = record["stamp"], stamp(profile, stage)
    if made["id"] == now["id"]:
        state = "current"
    else:
        what = [
            k
            for k, key in (("settings", "settings_id"), ("code", "code_id"))
            if made[key] != now[key]
        ] or ["libraries"]
        state = f"out of date: {' and '.join(what)} changed since"
    changed = output_problems(data, stage, record)
    if changed:
        names = [p.path.relative_to(data).as_posix() for p in changed]
        kinds = sorted({"missing" if not p.path.is_file() else "edited" for p in changed})
        shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
        state += f"; {' or '.join(kinds)} since: {shown} (make verify names them all)"
    return (
        f"{stage}: made {record['made_utc']} under profile '{made['profile']}', stamp "
        f"{made['id']} (settings {made['settings_id']}, code {made['code_id']}); {state}"
    )


def main(argv: list[str] | None = None) -> None:
    """Refresh the stamps of a profile's stages (Make runs this before it plans)."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--profile", default="default")
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--stage", choices=list(STAGES), action="append")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument(
        "--folder",
        action="store_true",
        help="print the profile's data folder (with --set or SET) and stop",
    )
    args = parser.parse_args(argv)
    try:
        profile = profile_from(args.profile, args.set)
    except ValueError as err:
        parser.exit(2, f"{err}\n")
    if args.folder:
        print(Path("data") / profile.name)
        return
    data = args.data or Path("data") / profile.name
    try:
        with writing(data, "make's stamp refresh"):
            check_folder(profile, data)
            refresh(profile, data, args.stage or list(STAGES))
    except FolderInUse as err:
        sys.exit(f"provenance: error: {err}")
    except ArtifactError as err:
        sys.exit(f"provenance: error: the stamps could not be written: {err.line()}")
    except OSError as err:
        sys.exit(
            f"provenance: error: the stamps could not be written: {err.filename}: {err.strerror}"
        )


def read_profile(
    path: Path, target: str, base: Profile | None = None, sections: tuple[str, ...] = ()
) -> Profile:
    """The resolved profile an earlier stage recorded in `path` (its provenance record, under
    "profile"); ArtifactError naming `target` if it is missing or unreadable. With `sections`,
    only those (e.g. env, expert) are read from the record, into `base`: a stage reads of an
    upstream record just what it uses, so that a settings class the record's stage never ran
    (a later stage's) may change without making the record unreadable."""
    require(path, target)
    try:
        recorded = json.loads(path.read_text())["profile"]
        if not sections:
            return from_dict(Profile, recorded)
        assert base is not None, "read_profile: sections need a base profile"
        hints = typing.get_type_hints(Profile)
        return dataclasses.replace(
            base, **{s: from_dict(hints[s], recorded[s], f"{s}.") for s in sections}
        )
    except json.JSONDecodeError as err:
        raise ArtifactError(path, f"not valid JSON ({err})", target) from None
    except ValueError as err:  # a setting that is not what it must be, named by from_dict
        raise ArtifactError(path, f"recorded settings: {err}", target) from None
    except (TypeError, KeyError, AttributeError) as err:
        raise ArtifactError(
            path, f"not a readable profile ({type(err).__name__}: {err})", target
        ) from None


if __name__ == "__main__":
    main()
