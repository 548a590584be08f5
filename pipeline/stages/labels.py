"""Stage `labels`: Lead/Lag and Climb/Dive from geometry alone, and the split (`make labels`).

From rollouts.parquet, with the rules of `pipeline.concepts` (geometry only): the pursuit angle
and the chase's flight-path angle of every step, Lead/Lag by `labels.lead_rule`, Climb when the
flight-path angle is positive. Then a train/val/test split stratified over the joint label
(Lead-Climb, Lead-Dive, Lag-Climb, Lag-Dive). By default whole episodes go to one split;
`split_by="sample"` splits rows (the paper's protocol).

Outputs: <data>/labels.parquet keyed by (episode, step), label_balance.parquet (rows and shares
of each joint label per split) and labels.json (the provenance record, with the profile).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.concepts import GEOMETRY_COLUMNS, JOINT_LABELS, joint_name, label
from pipeline.config import LabelConfig, Profile
from pipeline.infra.artifacts import read_table, write_table
from pipeline.infra.cli import StageError, stage_main
from pipeline.infra.provenance import status, write_record
from pipeline.tables.labels import BALANCE_SCHEMA, LABEL_SCHEMA
from pipeline.tables.rollouts import read_rollouts
from pipeline.tables.shared import SPLITS

__all__ = ["balance", "main", "split"]


def _joint(labels: pd.DataFrame) -> np.ndarray:
    """Joint label code 0..3: 2 * Lead + Climb."""
    return 2 * labels["concept_lead"].to_numpy(int) + labels["concept_climb"].to_numpy(int)


def _assign(strata: np.ndarray, cfg: LabelConfig) -> np.ndarray:
    """A split index per unit (episode or row), proportional within each stratum."""
    rng = np.random.default_rng(cfg.seed)
    order = np.lexsort((rng.permutation(len(strata)), strata))  # by stratum, random within
    # Low-discrepancy positions spread every stratum over the splits in proportion.
    u = (np.arange(len(order)) * 0.6180339887498949 + rng.random()) % 1.0
    which = np.where(
        u < cfg.test_fraction, 2, np.where(u < cfg.test_fraction + cfg.val_fraction, 1, 0)
    )
    out = np.empty(len(order), dtype=int)
    out[order] = which
    for k in (1, 2):  # a split must not come out empty when there are enough units
        if not (out == k).any() and len(out) >= len(SPLITS):
            largest = np.bincount(out, minlength=3).argmax()
            out[np.flatnonzero(out == largest)[0]] = k
    return out


def split(labels: pd.DataFrame, cfg: LabelConfig) -> pd.Series:
    """The split of every row, stratified over the joint label."""
    joint = _joint(labels)
    if cfg.split_by == "sample":
        which = _assign(joint, cfg)
    else:
        episodes, inverse = np.unique(labels["episode"].to_numpy(), return_inverse=True)
        if len(episodes) < len(SPLITS):
            raise StageError(
                f"{len(episodes)} episodes cannot fill {len(SPLITS)} splits; log more rollouts"
            )
        counts = np.zeros((len(episodes), 4), dtype=int)
        np.add.at(counts, (inverse, joint), 1)
        which = _assign(counts.argmax(axis=1), cfg)[inverse]  # stratum: the dominant label
    return pd.Series(np.asarray(SPLITS, dtype=object)[which], index=labels.index, name="split")


def balance(labels: pd.DataFrame) -> pd.DataFrame:
    """Rows and shares of each joint label per split."""
    rows = []
    for name in SPLITS:
        part = labels[labels["split"] == name]
        for lead, climb in JOINT_LABELS:
            n = int(((part["concept_lead"] == lead) & (part["concept_climb"] == climb)).sum())
            rows.append(
                {
                    "split": name,
                    "concept_lead": lead,
                    "concept_climb": climb,
                    "rows": n,
                    "share": n / max(len(part), 1),
                }
            )
    return pd.DataFrame(rows)


def run(profile: Profile, data: Path) -> None:
    rollouts = read_rollouts(data / "rollouts.parquet", columns=list(GEOMETRY_COLUMNS))
    labels = label(rollouts, profile.labels.lead_rule, profile.labels.climb_deadband_deg)
    labels["split"] = split(labels, profile.labels)
    table = balance(labels)
    write_table(table, data / "label_balance.parquet", BALANCE_SCHEMA)
    # The record first, the Make target last: a stage killed in between is rerun by Make.
    write_table(
        labels,
        data / "labels.parquet",
        LABEL_SCHEMA,
        before_replace=lambda tmp: write_record(
            profile, profile, data, "labels", pending={"labels.parquet": tmp}
        ),
    )
    print(
        f"labels: {len(labels)} rows ({profile.labels.split_by} split) -> {data / 'labels.parquet'}"
    )
    level = 1.0 - labels["labelled_climb"].mean()
    print(
        f"  Climb/Dive unlabelled (within {profile.labels.climb_deadband_deg:g} deg of level): "
        f"{level:.1%} of the rows"
    )
    for name in SPLITS:
        part = table[table["split"] == name]
        shares = ", ".join(
            f"{joint_name(r.concept_lead, r.concept_climb)} {r.share:.2f}"
            for r in part.itertuples()
        )
        print(f"  {name}: {int(part['rows'].sum())} rows; {shares}")


def show(profile: Profile, data: Path) -> None:
    """Print how the finished stage's outputs were made and what they hold."""
    print(status(profile, data, "labels"))
    table = read_table(data / "label_balance.parquet", BALANCE_SCHEMA)
    for name in SPLITS:
        part = table[table["split"] == name]
        shares = ", ".join(
            f"{joint_name(r.concept_lead, r.concept_climb)} {r.share:.2f}"
            for r in part.itertuples()
        )
        print(f"  {name}: {int(part['rows'].sum())} rows; {shares}")


def main(argv: list[str] | None = None) -> None:
    stage_main("labels", __doc__.splitlines()[0], run, show, argv)


if __name__ == "__main__":
    main()
