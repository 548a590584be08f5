"""The tables of stage `labels`: labels.parquet and label_balance.parquet.

Apart from `pipeline.tables` so that the expert and its rollouts do not depend on the label
columns (see that module); data/README.md documents each column.
"""

from __future__ import annotations

from pipeline.infra.artifacts import Column, Schema
from pipeline.tables.shared import SPLITS

__all__ = ["BALANCE_SCHEMA", "LABEL_SCHEMA"]

# ------------------------------------------------------------------ labels
LABEL_SCHEMA = Schema(
    "labels",
    (
        Column("episode", "int64", "episode index (as in rollouts.parquet)"),
        Column("step", "int64", "agent step within the episode"),
        Column("pursuit_angle_deg", "float64", "signed pursuit angle off the line of sight, deg"),
        Column("flight_path_deg", "float64", "chase flight-path angle: > 0 Climb, else Dive"),
        Column("concept_lead", "bool", "True = Lead pursuit, False = Lag (see lead_rule)"),
        Column("concept_climb", "bool", "True = Climb, False = Dive (the sign of flight_path_deg)"),
        Column("labelled_lead", "bool", "the Lead/Lag pair is labelled (always, today)"),
        Column(
            "labelled_climb",
            "bool",
            "the Climb/Dive pair is labelled: |flight_path_deg| > deadband",
        ),
        Column("split", "string", "train, val or test", values=SPLITS),
    ),
    target="labels",
    nonempty=True,
    key=("episode", "step"),
)
BALANCE_SCHEMA = Schema(
    "label_balance",
    (
        Column("split", "string", "train, val or test", values=SPLITS),
        Column("concept_lead", "bool", "Lead (True) or Lag"),
        Column("concept_climb", "bool", "Climb (True) or Dive"),
        Column("rows", "int64", "rows of this joint label in the split"),
        Column("share", "float64", "share of the split's rows"),
    ),
    target="labels",
)
