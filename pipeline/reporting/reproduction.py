"""`make check-reproduction`: which artifacts of a run equal the ones recorded in the repository.

`reproduction/<profile>.json` holds content digests of the artifacts a chain made on the machine
named in it: tables without their wall-clock columns (`seconds`, `seconds_<part>`), the
expert's weights (`policy.pth` inside policy.zip) and every CCW-Net model's tensors. Two
machines that give the same digests trained the same networks from the same seed; the first
artifact that differs, in stage order, is where they part. `--write` records this run's.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.config import Profile
from pipeline.infra.artifacts import ArtifactError, atomic_path
from pipeline.infra.cli import remake_command
from pipeline.infra.graph import STAGES
from pipeline.infra.provenance import read_record
from pipeline.profiles import profile_from

__all__ = ["content_digest", "digests", "main"]

ROOT = Path(__file__).resolve().parents[2]
_KINDS = (".parquet", ".zip", ".pt")


def _wall_clock_aside(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.drop(
        columns=[c for c in frame.columns if c == "seconds" or c.startswith("seconds_")]
    )


def _table_digest(path: Path) -> str:
    frame = _wall_clock_aside(pd.read_parquet(path))
    h = hashlib.sha256()
    for col in sorted(frame.columns):
        values = frame[col].to_numpy()
        h.update(col.encode() + b"\0")
        h.update(
            values.tobytes()
            if values.dtype.kind in "biuf"
            else "\0".join(map(str, values)).encode()
        )
    return h.hexdigest()


def _tensors_digest(path: Path) -> str:
    import torch

    h = hashlib.sha256()

    def visit(obj, key: str) -> None:
        if isinstance(obj, torch.Tensor):
            h.update(
                key.encode() + b"\0" + np.ascontiguousarray(obj.detach().cpu().numpy()).tobytes()
            )
        elif isinstance(obj, dict):
            for k in sorted(obj, key=str):
                visit(obj[k], f"{key}/{k}")
        elif isinstance(obj, list | tuple):
            for i, v in enumerate(obj):
                visit(v, f"{key}/{i}")

    visit(torch.load(path, map_location="cpu", weights_only=True), "")
    return h.hexdigest()


def content_digest(path: Path) -> str:
    """SHA-256 of what an artifact holds, not of its bytes (write times, wall-clock columns)."""
    if path.suffix == ".parquet":
        return _table_digest(path)
    if path.suffix == ".zip":
        with zipfile.ZipFile(path) as z:
            return hashlib.sha256(z.read("policy.pth")).hexdigest()
    return _tensors_digest(path)


def digests(data: Path) -> dict[str, str]:
    """Content digests of every table and model the stages' records list, in stage order."""
    out = {}
    for stage in STAGES:
        try:
            outputs = read_record(data, stage)["outputs"]
        except ArtifactError:
            continue
        for rel in sorted(outputs):
            if rel.endswith(_KINDS) and not rel.startswith("timings/"):
                out[rel] = content_digest(data / rel)
            if rel == "expert/training.parquet":  # one digest per round: where training parts
                out.update(_round_digests(data / rel, rel))
    return out


def unreadable_records(data: Path, profile: Profile) -> dict[str, str]:
    """The stages whose record is there but cannot be read, each with the error's line."""
    found = {}
    for stage, spec in STAGES.items():
        if (data / spec.record).is_file():
            try:
                read_record(data, stage)
            except ArtifactError as err:
                found[stage] = err.line(remake_command(stage, profile, data))
    return found


def _stage_of(rel: str) -> str | None:
    """The stage whose outputs hold an artifact (a digest's name)."""
    top = rel.split("/", 1)[0].split("[", 1)[0]
    return next((name for name, spec in STAGES.items() if top in spec.outputs), None)


def _round_digests(path: Path, rel: str) -> dict[str, str]:
    """A digest per row of the expert's training log (the BC fit, each DAgger round, each PPO
    update), so that two machines' first differing round is named."""
    frame = _wall_clock_aside(pd.read_parquet(path))
    return {
        f"{rel}[{row.phase} {row.update}]":  # repr: a float's exact shortest form
        hashlib.sha256("\0".join(map(repr, row[1:])).encode()).hexdigest()
        for row in frame.itertuples()
    }


_MKL_PROBE = "import torch; torch.ones(64, 64) @ torch.ones(64, 64)"


def mkl_branch(verbose_line: str) -> str:
    """The instruction set MKL reports in its MKL_VERBOSE banner ("... for Intel(R) 64
    architecture Intel(R) Advanced Vector Extensions 2 (Intel(R) AVX2) enabled processors, ..."):
    the last parenthesised name before "enabled processors" or "with support", e.g. "AVX2", or
    where there is none, the processors its generic branch names ("Intel(R) Architecture")."""
    head = re.split(r" enabled processors| with support", verbose_line, maxsplit=1)[0]
    names = re.findall(r"\(Intel\(R\) ([^()]+)\)", head)
    if names:
        return names[-1]
    # Where MKL takes no instruction-set branch of its own (an AMD EPYC: "... for Intel(R) 64
    # architecture Intel(R) Architecture processors, ..."), the processors it names.
    generic = re.search(r"architecture (.+?) processors", verbose_line)
    return generic.group(1) if generic else "unknown"


def machine() -> dict[str, str]:
    """What decides a run's bytes beyond seed and code: the CPU model and the branch MKL takes
    on it (its banner, from a product run with MKL_VERBOSE=1 in a child process)."""
    cpu = platform.processor() or "unknown"
    try:
        names = [
            ln.split(":", 1)[1].strip()
            for ln in Path("/proc/cpuinfo").read_text().splitlines()
            if ln.startswith("model name")
        ]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    env = {**os.environ, "MKL_VERBOSE": "1"}
    try:
        out = subprocess.run(
            [sys.executable, "-c", _MKL_PROBE], env=env, capture_output=True, text=True, timeout=120
        ).stdout
    except (OSError, subprocess.TimeoutExpired):
        out = ""
    banner = next(
        (ln for ln in out.splitlines() if ln.startswith("MKL_VERBOSE") and "architecture" in ln), ""
    )
    mkl = mkl_branch(banner)  # "unknown" without a banner (no MKL, or the probe failed)
    if os.environ.get("MKL_CBWR"):
        mkl += f" (MKL_CBWR={os.environ['MKL_CBWR']})"
    return {"cpu": cpu, "mkl_branch": mkl}


def _describe(m: dict[str, str] | None) -> str:
    if not m:
        return "not recorded"
    return f"{m.get('cpu', 'unknown')}, MKL's {m.get('mkl_branch', 'unknown')} branch"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="make check-reproduction", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--profile", default="smoke")
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--reference", type=Path, default=None, help="reproduction/<profile>.json")
    parser.add_argument(
        "--write", action="store_true", help="record this run's digests as the reference"
    )
    args = parser.parse_args(argv)
    try:
        profile = profile_from(args.profile, [])
    except ValueError as err:
        parser.exit(2, f"check-reproduction: error: {err}\n")
    data = args.data or Path("data") / args.profile
    reference = args.reference or ROOT / "reproduction" / f"{args.profile}.json"
    mine = digests(data)
    if not mine:
        sys.exit(
            f"check-reproduction: error: {data}: no stage records (make all PROFILE={args.profile})"
        )
    if args.write:
        with atomic_path(reference) as tmp:
            tmp.write_text(
                json.dumps(
                    {"profile": args.profile, "machine": machine(), "digests": mine}, indent=1
                )
                + "\n"
            )
        print(f"check-reproduction: {len(mine)} digests written to {reference}")
        return
    try:
        record = json.loads(reference.read_text())
        recorded = record["digests"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        sys.exit(f"check-reproduction: error: {reference}: no recorded digests ({err})")
    same = [r for r in recorded if mine.get(r) == recorded[r]]
    differ = [r for r in recorded if r in mine and mine[r] != recorded[r]]
    missing = [r for r in recorded if r not in mine]
    print(
        f"check-reproduction: {data} against {reference.name}: {len(same)} of {len(recorded)} "
        f"artifacts as recorded"
    )
    if differ:
        print(
            f"check-reproduction: first to differ (stage order): {differ[0]}; {len(differ)} differ"
        )
        # MKL's branch is the one numerical path the project does not pin (docs/reproducibility.md).
        print(
            f"check-reproduction: the reference's machine: {_describe(record.get('machine'))}; "
            f"this machine: {_describe(machine())}"
        )
    broken = unreadable_records(data, profile)
    for stage, line in broken.items():
        of = [r for r in missing if _stage_of(r) == stage]
        print(
            f"check-reproduction: {len(of)} not checked: the record of {stage} is unreadable: {line}"
        )
    missing = [r for r in missing if _stage_of(r) not in broken]
    if missing:
        print(f"check-reproduction: not made here: {', '.join(missing)}")
    if differ or missing or broken:
        sys.exit(1)


if __name__ == "__main__":
    main()
