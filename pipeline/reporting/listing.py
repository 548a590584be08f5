"""`make list` and `python -m pipeline.stages --help`: the stages, and what exists under data/.

For each data folder: its profile, each stage made and whether it is current, the CCW-Net runs,
the explained runs and held-out flights that `make debrief` can take, and the debriefs written.
It only reads; a file it cannot read is named as such, never an error.
"""

from __future__ import annotations

import ast
import json
import re
import sys
from pathlib import Path

import pandas as pd

from pipeline.infra.artifacts import ArtifactError
from pipeline.infra.graph import STAGES
from pipeline.infra.lock import holder
from pipeline.infra.provenance import status
from pipeline.profiles import PROFILES, profile_from

__all__ = ["folders", "listing", "main", "stage_lines"]

_STAGES_DIR = Path(__file__).resolve().parents[1] / "stages"


def stage_lines() -> list[str]:
    """One line per stage module: its name and the first line of its docstring (read, not
    imported: the stages' imports take seconds)."""
    lines = []
    names = [p.stem for p in _STAGES_DIR.glob("*.py") if not p.stem.startswith("_")]
    for name in sorted(
        names, key=lambda n: (list(STAGES).index(n) if n in STAGES else len(STAGES), n)
    ):
        doc = ast.get_docstring(ast.parse((_STAGES_DIR / f"{name}.py").read_text())) or ""
        first = doc.splitlines()[0] if doc else ""
        what = first.split(":", 1)[1].strip() if ":" in first else first
        what = re.sub(r"\s*\(`?make [a-z]+`?\)\.?$", "", what)
        lines.append(f"  {name:<9} {what}")
    return lines


def folders(root: Path) -> list[tuple[Path, str, tuple[str, ...]]]:
    """(folder, base profile, overrides) of each folder under root that a stage has stamped."""
    out = []
    for folder in (
        sorted(p for p in root.iterdir() if (p / "provenance").is_dir()) if root.is_dir() else []
    ):
        name, overrides = folder.name, ()
        for stage in STAGES.values():
            try:
                recorded = json.loads((folder / stage.record).read_text())["profile"]
                name, overrides = recorded["name"], tuple(recorded.get("overrides", ()))
                break
            except (OSError, ValueError, KeyError, TypeError):
                continue
        base = name.split("+", 1)[0]
        if base in PROFILES:
            out.append((folder, base, overrides))
    return out


def _runs(data: Path) -> str:
    """The runs in ccwnet/runs.parquet, as a grid when they are one ('' when none)."""
    try:
        runs = pd.read_parquet(data / "ccwnet" / "runs.parquet", columns=["head", "regime", "seed"])
    except (OSError, ValueError):
        return ""
    heads, regimes = list(dict.fromkeys(runs["head"])), list(dict.fromkeys(runs["regime"]))
    seeds = sorted({int(s) for s in runs["seed"]})
    if len(runs) == len(heads) * len(regimes) * len(seeds) == len(runs.drop_duplicates()):
        return (
            f"{len(runs)}, <head>-<regime>-s<seed> for head {', '.join(heads)}; regime "
            f"{', '.join(regimes)}; seed {_seeds(seeds)}"
        )
    return f"{len(runs)}: " + ", ".join(f"{r.head}-{r.regime}-s{r.seed}" for r in runs.itertuples())


def _flights(data: Path) -> tuple[list[str], list[int]]:
    """The explained runs and the held-out flight seeds in eval/flights.parquet."""
    try:
        flights = pd.read_parquet(
            data / "eval" / "flights.parquet", columns=["head", "regime", "seed", "flight_seed"]
        )
    except (OSError, ValueError):
        return [], []
    runs = flights[["head", "regime", "seed"]].drop_duplicates()
    names = [f"{r.head}-{r.regime}-s{r.seed}" for r in runs.itertuples()]
    return names, sorted(int(s) for s in flights["flight_seed"].unique())


def _debriefs(data: Path) -> list[str]:
    return sorted(
        f"{md.parents[2].name} flight {md.parents[1].name} ({md.parent.name})"
        for md in (data / "debrief").glob("*/*/*/debrief.md")
    )


def _seeds(seeds: list[int]) -> str:
    if seeds and seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 2:
        return f"{seeds[0]}-{seeds[-1]} ({len(seeds)})"
    return ", ".join(map(str, seeds))


def _folder_lines(folder: Path, base: str, overrides: tuple[str, ...]) -> list[str]:
    try:
        profile = profile_from(base, list(overrides))
    except ValueError as err:
        return [f"{folder}/: profile {base} with {', '.join(overrides)}: {err}"]
    lines = [f"{folder}/ (make ... {profile.make_args()})"]
    using = holder(folder)
    if using is not None:
        lines.append(f"  in use by {using.line()}")
    for stage in STAGES:
        try:
            state = status(profile, folder, stage).split("; ", 1)[1]
        except (
            ArtifactError,
            KeyError,
            TypeError,
            ValueError,
        ):  # a listing names what it cannot read
            state = (
                "not made" if not (folder / STAGES[stage].target).exists() else "record unreadable"
            )
        lines.append(f"  {stage:<9} {state}")
    runs = _runs(folder)
    if runs:
        lines.append(f"  runs: {runs}")
    explained, seeds = _flights(folder)
    if explained:
        lines.append(f"  make debrief RUN= one of: {', '.join(explained)}")
        lines.append(f"  make debrief FLIGHT= one of the held-out flights {_seeds(seeds)}")
    debriefs = _debriefs(folder)
    lines.append(f"  debriefs: {', '.join(debriefs) if debriefs else 'none yet'}")
    return lines


def listing(root: Path = Path("data")) -> str:
    """The stages and every data folder's contents, as text."""
    lines = [
        "Stages (make <stage> PROFILE=<profile>, or python -m pipeline.stages <stage> "
        "--profile <profile> [--data FOLDER] [--set KEY=VALUE]):",
        *stage_lines(),
        "",
        f"Profiles: {', '.join(PROFILES)}",
        "",
    ]
    found = folders(root)
    if not found:
        lines.append(
            f"No data yet under {root}/: make all PROFILE=smoke makes some in a few minutes."
        )
    for folder, base, overrides in found:
        lines += [*_folder_lines(folder, base, overrides), ""]
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    root = Path(args[0]) if args else Path("data")
    sys.stdout.write(listing(root))


if __name__ == "__main__":
    main()
