"""The pipeline's stages as Make and the provenance checks see them: what each reads, writes
and depends on, and the settings its outputs depend on."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from pipeline.config import Profile

__all__ = ["RESULT_FREE", "STAGES", "Stage", "closure", "stage_settings"]

RESULT_FREE = frozenset({"workers", "n_workers"})
"""Settings that change how fast a stage runs, never what it computes: not in the stamps."""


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
        Stage(
            "expert", ("env", "expert"), (), "expert/policy.zip", "expert/config.json", ("expert",)
        ),
        Stage(
            "rollouts",
            ("rollouts",),
            ("expert",),
            "rollouts.parquet",
            "rollouts.json",
            ("rollouts.parquet", "rollouts.json"),
        ),
        Stage(
            "labels",
            ("labels",),
            ("rollouts",),
            "labels.parquet",
            "labels.json",
            ("label_balance.parquet", "labels.parquet", "labels.json"),
        ),
        Stage(
            "donors",
            ("matching",),
            ("rollouts", "labels"),
            "donors/donors.parquet",
            "donors/config.json",
            ("donors",),
        ),
        Stage(
            "ccwnet",
            ("ccwnet",),
            ("rollouts", "labels", "donors"),
            "ccwnet/runs.parquet",
            "ccwnet/config.json",
            ("ccwnet",),
        ),
        Stage(
            "evaluate",
            ("evaluate",),
            ("expert", "labels", "donors", "ccwnet"),
            "eval/metrics.parquet",
            "eval/config.json",
            ("eval",),
        ),
        Stage(
            "report",
            ("report",),
            ("expert", "ccwnet", "evaluate"),
            "report/REPORT.md",
            "report/config.json",
            ("report",),
        ),
    )
}


def closure(stage: str) -> list[str]:
    """The stage and every stage upstream of it, upstream first."""
    out: list[str] = []
    for up in STAGES[stage].upstream:
        out += [s for s in closure(up) if s not in out]
    return [*out, stage]


def _without_result_free(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_result_free(v) for k, v in value.items() if k not in RESULT_FREE}
    return value


def stage_settings(profile: Profile, stage: str) -> dict[str, Any]:
    """The parts of the profile the stage's outputs depend on: its own and those upstream."""
    fields = sorted({f for s in closure(stage) for f in STAGES[s].settings})
    return {
        "name": profile.name,
        **{f: _without_result_free(dataclasses.asdict(getattr(profile, f))) for f in fields},
    }
