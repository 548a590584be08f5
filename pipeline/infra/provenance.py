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
import ast
import dataclasses
import hashlib
import importlib.metadata
import json
import os
import sys
import typing
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import cache
from pathlib import Path
from typing import Any

from pipeline.config import Profile, from_dict, profile_from
from pipeline.infra.artifacts import ArtifactError, atomic_path, reading, require

__all__ = [
    "STAGES",
    "Stage",
    "check_folder",
    "check_upstream",
    "code_hashes",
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

ROOT = Path(__file__).resolve().parents[2]
_PACKAGES_OF_PROJECT = ("aircraft", "ccwnet", "pipeline")
LIBRARIES = ("jsbsim", "numpy", "pandas", "pyarrow", "torch", "gymnasium", "stable_baselines3")
"""Third-party libraries whose version is part of every stamp."""
RESULT_FREE = frozenset({"workers", "n_workers"})
"""Settings that change how fast a stage runs, never what it computes: not in the stamps."""
NOT_CODE = frozenset({"pipeline.config", "pipeline.infra.provenance"})
"""Modules whose hash is left out of the code hashes: the profiles' values are the stamps'
settings already (editing one stage's settings must not rerun every stage), and provenance
only records how outputs were made."""


@dataclass(frozen=True)
class Stage:
    """One stage as Make and the provenance checks see it (paths relative to the data folder)."""

    name: str
    settings: tuple[str, ...]
    """The Profile fields the stage reads itself."""
    upstream: tuple[str, ...]
    """The stages whose outputs it reads."""
    target: str
    """Its Make target: written last."""
    record: str
    """Its provenance record."""
    outputs: tuple[str, ...]
    """What it writes: files, or one folder it replaces whole."""


STAGES: dict[str, Stage] = {
    s.name: s
    for s in (
        Stage("expert", ("env", "expert"), (), "expert/policy.zip", "expert/config.json",
              ("expert",)),
        Stage("rollouts", ("rollouts",), ("expert",), "rollouts.parquet", "rollouts.json",
              ("rollouts.parquet", "rollouts.json")),
        Stage("labels", ("labels",), ("rollouts",), "labels.parquet", "labels.json",
              ("label_balance.parquet", "labels.parquet", "labels.json")),
        Stage("donors", ("matching",), ("rollouts", "labels"), "donors/donors.parquet",
              "donors/config.json", ("donors",)),
        Stage("ccwnet", ("ccwnet",), ("rollouts", "labels", "donors"), "ccwnet/runs.parquet",
              "ccwnet/config.json", ("ccwnet",)),
        Stage("evaluate", ("evaluate",), ("expert", "labels", "donors", "ccwnet"),
              "eval/metrics.parquet",
              "eval/config.json", ("eval",)),
        Stage("report", ("report",), ("expert", "ccwnet", "evaluate"), "report/REPORT.md",
              "report/config.json", ("report",)),
    )
}  # fmt: skip


def _closure(stage: str) -> list[str]:
    """The stage and every stage upstream of it, upstream first."""
    out: list[str] = []
    for up in STAGES[stage].upstream:
        out += [s for s in _closure(up) if s not in out]
    return [*out, stage]


def _without_result_free(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_result_free(v) for k, v in value.items() if k not in RESULT_FREE}
    return value


def settings(profile: Profile, stage: str) -> dict[str, Any]:
    """The parts of the profile the stage's outputs depend on: its own and those upstream."""
    fields = sorted({f for s in _closure(stage) for f in STAGES[s].settings})
    return {"name": profile.name,
            **{f: _without_result_free(dataclasses.asdict(getattr(profile, f))) for f in fields}}  # fmt: skip


# ------------------------------------------------------------------- code
def _module_file(module: str) -> Path | None:
    base = ROOT.joinpath(*module.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _is_package(module: str) -> bool:
    path = _module_file(module)
    return path is not None and path.name == "__init__.py"


def _absolute(module: str, node: ast.ImportFrom) -> str:
    """The module an `ImportFrom` in `module` reads, relative imports resolved."""
    base = node.module or ""
    if not node.level:
        return base
    package = module if _is_package(module) else module.rpartition(".")[0]
    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
    return ".".join([*parts, base]) if base else ".".join(parts)


def _reexports(package: str) -> dict[str, str] | None:
    """For a package whose __init__ only gathers names (imports, `__all__`, docs), the module
    that defines each name it exports; None for a package with code of its own."""
    tree = ast.parse(_module_file(package).read_text(), filename=package)
    found: dict[str, str] = {}
    for node in tree.body:
        if isinstance(node, ast.ImportFrom):
            source = _absolute(package, node)
            for alias in node.names:
                found[alias.asname or alias.name] = _defining(source, alias.name)
        elif not (isinstance(node, ast.Import) or _is_all(node) or _is_docstring(node)):
            return None
    return found


def _is_all(node: ast.stmt) -> bool:
    return isinstance(node, ast.Assign) and [getattr(t, "id", "") for t in node.targets] == [
        "__all__"
    ]


def _is_docstring(node: ast.stmt) -> bool:
    return isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)


def _defining(module: str, name: str) -> str:
    """The project module whose code `from module import name` runs for `name`."""
    if _module_file(f"{module}.{name}") is not None:
        return f"{module}.{name}"
    if module.split(".")[0] in _PACKAGES_OF_PROJECT and _is_package(module):
        names = _reexports(module)
        if names is not None and name in names:
            return names[name]
    return module


def _imports(module: str, tree: ast.Module) -> set[str]:
    """The project modules `module` imports (at any depth of its code), with their packages.

    A package whose __init__ only gathers names is no dependency of its own: importing a name
    through it depends on the module that defines the name, so that editing one part of a
    library does not rerun the stages that use another part of it."""
    found: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(module, node)
            names = [_defining(base, a.name) for a in node.names] if node.names[0].name != "*" \
                else [base]
        for name in names:
            parts = name.split(".")
            if parts[0] not in _PACKAGES_OF_PROJECT:
                continue
            for k in range(1, len(parts) + 1):  # a package's __init__ runs on import too
                prefix = ".".join(parts[:k])
                if _module_file(prefix) is None:
                    continue
                if k < len(parts) and _is_package(prefix) and _reexports(prefix) is not None:
                    continue  # it only gathers names: its imports run, its code is none
                found.add(prefix)
    return found - {module}


def _strip_docstrings(tree: ast.Module) -> ast.Module:
    """The tree without its bare string statements: docs are not code."""
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list):
            kept = [s for s in body
                    if not (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant)
                            and isinstance(s.value.value, str))]  # fmt: skip
            node.body = kept or [ast.Pass()]
    return tree


@cache
def code_hashes(module: str) -> dict[str, str]:
    """SHA-256 of the code (comments and docstrings aside) of `module` and of every project
    module it imports, transitively, by module name."""
    hashes: dict[str, str] = {}
    todo = [module]
    while todo:
        name = todo.pop()
        if name in hashes:
            continue
        tree = ast.parse(_module_file(name).read_text(), filename=name)
        if name not in NOT_CODE:  # a stage that runs a settings class's code imports it itself
            todo += sorted(_imports(name, tree))
        hashes[name] = hashlib.sha256(ast.dump(_strip_docstrings(tree)).encode()).hexdigest()
    return {k: v for k, v in sorted(hashes.items()) if k not in NOT_CODE}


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


# ----------------------------------------------------------------- stamps
def stamp(profile: Profile, stage: str) -> dict[str, Any]:
    """What the stage's outputs depend on besides its input files, with short hashes."""
    wanted = settings(profile, stage)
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
    files = [(f"{folder}/{p.relative_to(staged)}", p) for p in sorted(staged.rglob("*"))
             if p.is_file() and not p.name.startswith(".")]  # fmt: skip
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
    return ArtifactError(where, f"holds the data of profile '{made}', not '{profile.name}': run "
                                f"profile '{made}' on {data}, or give profile '{profile.name}' a "
                                f"folder of its own (data/{profile.name} by default)")  # fmt: skip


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
                raise ArtifactError(path, f"was made from other {source} outputs than those in "
                                          f"{data / STAGES[source].record}", up)  # fmt: skip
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
            found.append(ArtifactError(file, f"is not the file {stage} wrote (its SHA-256 differs "
                                             f"from {path})", stage))  # fmt: skip
    return found


def status(profile: Profile, data: Path, stage: str) -> str:
    """One line: the stamp the stage's outputs were made with, and whether it is current."""
    record = read_record(data, stage)
    made, now = record["stamp"], stamp(profile, stage)
    if made["id"] == now["id"]:
        state = "current"
    else:
        what = [k for k, key in (("settings", "settings_id"), ("code", "code_id"))
                if made[key] != now[key]] or ["libraries"]  # fmt: skip
        state = f"out of date: {' and '.join(what)} changed since"
    return (f"{stage}: made {record['made_utc']} under profile '{made['profile']}', stamp "
            f"{made['id']} (settings {made['settings_id']}, code {made['code_id']}); {state}")  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    """Refresh the stamps of a profile's stages (Make runs this before it plans)."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--profile", default="default")
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--stage", choices=list(STAGES), action="append")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--folder", action="store_true",
                        help="print the profile's data folder (with --set or SET) and stop")  # fmt: skip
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
        check_folder(profile, data)
        refresh(profile, data, args.stage or list(STAGES))
    except ArtifactError as err:
        sys.exit(f"provenance: error: {err.line()}")
    except OSError as err:
        sys.exit(f"provenance: error: {err.filename}: {err.strerror}")


def read_profile(path: Path, target: str, base: Profile | None = None,
                 sections: tuple[str, ...] = ()) -> Profile:  # fmt: skip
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
        return dataclasses.replace(base, **{s: from_dict(hints[s], recorded[s], f"{s}.") for s in sections})
    except json.JSONDecodeError as err:
        raise ArtifactError(path, f"not valid JSON ({err})", target) from None
    except ValueError as err:  # a setting that is not what it must be, named by from_dict
        raise ArtifactError(path, f"recorded settings: {err}", target) from None
    except (TypeError, KeyError, AttributeError) as err:
        raise ArtifactError(path, f"not a readable profile ({type(err).__name__}: {err})", target) from None


if __name__ == "__main__":
    main()
