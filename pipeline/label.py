"""Stage `labels`: Lead/Lag and Climb/Dive from geometry alone, and the split (`make labels`).

From rollouts.parquet, with `aircraft.geometry` only: the pursuit angle and the chase's
flight-path angle (> 0 Climb, else Dive) at every step. Lead (default rule "track"): the nose
points at the lead's path ahead of the lead, 0 < pursuit angle < aspect; else Lag. DESIGN.md's
literal rule (pursuit angle > 0, `lead_rule="line_of_sight"`) labels a chase flying parallel
inside the cone as Lead, which made 99.85% of the expert's steps Lead. Then a train/val/test split
stratified over the joint label (Lead-Climb, Lead-Dive, Lag-Climb, Lag-Dive). By default whole
episodes go to one split; `split_by="sample"` splits rows (the paper's protocol).

Outputs: <data>/labels.parquet keyed by (episode, step), label_balance.parquet (rows and shares
of each joint label per split) and labels.json (the profile).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from aircraft.geometry import flight_path_deg, nose_vector, pursuit_angle_deg
from pipeline.artifacts import Column, Schema, write_table
from pipeline.cli import StageError, parse_stage_args, run_stage
from pipeline.config import LabelConfig, Profile, write_config
from pipeline.rollout import read_rollouts

__all__ = ["BALANCE_SCHEMA", "JOINT_LABELS", "LABEL_SCHEMA", "SPLITS", "joint_name", "label", "main",
           "split"]  # fmt: skip

SPLITS = ("train", "val", "test")
JOINT_LABELS = ((True, True), (True, False), (False, True), (False, False))
"""The four treatment groups as (Lead?, Climb?), in the order tables list them."""
LABEL_SCHEMA = Schema(
    "labels",
    (
        Column("episode", "int64", "episode index (as in rollouts.parquet)"),
        Column("step", "int64", "agent step within the episode"),
        Column("pursuit_angle_deg", "float64", "signed pursuit angle off the line of sight, deg"),
        Column("flight_path_deg", "float64", "chase flight-path angle: > 0 Climb, else Dive"),
        Column("concept_lead", "bool", "True = Lead pursuit, False = Lag (see lead_rule)"),
        Column("concept_climb", "bool", "True = Climb, False = Dive"),
        Column("split", "string", "train, val or test"),
    ),
    target="labels",
)
BALANCE_SCHEMA = Schema(
    "label_balance",
    (
        Column("split", "string", "train, val or test"),
        Column("concept_lead", "bool", "Lead (True) or Lag"),
        Column("concept_climb", "bool", "Climb (True) or Dive"),
        Column("rows", "int64", "rows of this joint label in the split"),
        Column("share", "float64", "share of the split's rows"),
    ),
    target="labels",
)
_GEOMETRY_COLUMNS = [
    "episode", "step",
    "lead_pos_n", "lead_pos_e", "lead_pos_d", "lead_vel_n", "lead_vel_e", "lead_vel_d",
    "chase_pos_n", "chase_pos_e", "chase_pos_d", "chase_vel_n", "chase_vel_e", "chase_vel_d",
    "chase_phi", "chase_theta", "chase_psi", "aspect_deg",
]  # fmt: skip


def _xyz(df: pd.DataFrame, prefix: str) -> np.ndarray:
    return df[[f"{prefix}_n", f"{prefix}_e", f"{prefix}_d"]].to_numpy(np.float64)


def label(rollouts: pd.DataFrame, lead_rule: str = "track") -> pd.DataFrame:
    """The continuous angles and boolean concepts of every row (no split yet).

    The lead's own velocity makes the angle `aspect` with the line of sight, in the same plane
    as the pursuit angle: a nose at 0 points at the lead, at `aspect` it flies parallel.
    """
    nose = nose_vector(*(rollouts[f"chase_{a}"].to_numpy() for a in ("phi", "theta", "psi")))
    pursuit = pursuit_angle_deg(
        _xyz(rollouts, "lead_pos"), _xyz(rollouts, "lead_vel"), _xyz(rollouts, "chase_pos"), nose
    )
    gamma = flight_path_deg(_xyz(rollouts, "chase_vel"))
    return pd.DataFrame({
        "episode": rollouts["episode"].to_numpy(np.int64),
        "step": rollouts["step"].to_numpy(np.int64),
        "pursuit_angle_deg": pursuit,
        "flight_path_deg": gamma,
        "concept_lead": _lead(pursuit, rollouts["aspect_deg"].to_numpy(), lead_rule),
        "concept_climb": gamma > 0.0,
    })  # fmt: skip


def _lead(pursuit: np.ndarray, aspect: np.ndarray, rule: str) -> np.ndarray:
    if rule == "line_of_sight":
        return pursuit > 0.0
    return (pursuit > 0.0) & (pursuit < aspect)  # pure pursuit and parallel both count as Lag


def joint_name(lead: bool, climb: bool) -> str:
    """Lead-Climb, Lead-Dive, Lag-Climb or Lag-Dive."""
    return f"{'Lead' if lead else 'Lag'}-{'Climb' if climb else 'Dive'}"


def _joint(labels: pd.DataFrame) -> np.ndarray:
    """Joint label code 0..3: 2 * Lead + Climb."""
    return 2 * labels["concept_lead"].to_numpy(int) + labels["concept_climb"].to_numpy(int)


def _assign(strata: np.ndarray, cfg: LabelConfig) -> np.ndarray:
    """A split index per unit (episode or row), proportional within each stratum."""
    rng = np.random.default_rng(cfg.seed)
    order = np.lexsort((rng.permutation(len(strata)), strata))  # by stratum, random within
    # Low-discrepancy positions spread every stratum over the splits in proportion.
    u = (np.arange(len(order)) * 0.6180339887498949 + rng.random()) % 1.0
    which = np.where(u < cfg.test_fraction, 2, np.where(u < cfg.test_fraction + cfg.val_fraction, 1, 0))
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
            rows.append({"split": name, "concept_lead": lead, "concept_climb": climb,
                         "rows": n, "share": n / max(len(part), 1)})  # fmt: skip
    return pd.DataFrame(rows)


def run(profile: Profile, data: Path) -> None:
    rollouts = read_rollouts(data / "rollouts.parquet", columns=_GEOMETRY_COLUMNS)
    labels = label(rollouts, profile.labels.lead_rule)
    labels["split"] = split(labels, profile.labels)
    write_config(profile, data / "labels.json")
    table = balance(labels)
    write_table(table, data / "label_balance.parquet", BALANCE_SCHEMA)
    write_table(labels, data / "labels.parquet", LABEL_SCHEMA)
    print(f"labels: {len(labels)} rows ({profile.labels.split_by} split) -> {data / 'labels.parquet'}")
    for name in SPLITS:
        part = table[table["split"] == name]
        shares = ", ".join(
            f"{joint_name(r.concept_lead, r.concept_climb)} {r.share:.2f}" for r in part.itertuples()
        )
        print(f"  {name}: {int(part['rows'].sum())} rows; {shares}")


def main(argv: list[str] | None = None) -> None:
    profile, data, _ = parse_stage_args(__doc__.splitlines()[0], argv)
    run_stage("labels", lambda: run(profile, data), data)


if __name__ == "__main__":
    main()
