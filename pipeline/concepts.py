"""The trail concepts: the pairs CCW-Net wraps, the four treatment groups, and the label rules.

Labels come from geometry alone (`aircraft.geometry`), per agent step:

- **Lead / Lag** from the pursuit angle, the nose's bearing off the line of sight towards where
  the lead is going. Rule `track` (the default): Lead iff 0 < pursuit angle < aspect, the nose
  pointing at the lead's path ahead of the lead; Lag otherwise (behind the lead, at it, or
  diverging from its path). Rule `line_of_sight`: Lead iff pursuit angle > 0, under which a
  chase flying parallel inside the cone is always Lead.
- **Climb / Dive** from the chase's flight-path angle: Climb iff it is > 0.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from aircraft.geometry import flight_path_deg, nose_vector, pursuit_angle_deg
from ccwnet import ConceptSpec

__all__ = [
    "GEOMETRY_COLUMNS",
    "JOINT_LABELS",
    "LEAD_RULES",
    "SPEC",
    "TREATMENT_COLUMNS",
    "joint_name",
    "label",
    "lead",
]

SPEC = ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive")))
"""The trail concepts, pair by pair; the treatment is TREATMENT_COLUMNS, one per pair."""
TREATMENT_COLUMNS = ("concept_lead", "concept_climb")
"""Per pair, the boolean column that is True when the pair's first concept is active."""
JOINT_LABELS = ((True, True), (True, False), (False, True), (False, False))
"""The four treatment groups as (Lead?, Climb?), in the order tables list them."""
LEAD_RULES = ("track", "line_of_sight")
"""The Lead/Lag rules `label` knows (see the module docstring)."""
GEOMETRY_COLUMNS = (
    "episode", "step",
    "lead_pos_n", "lead_pos_e", "lead_pos_d", "lead_vel_n", "lead_vel_e", "lead_vel_d",
    "chase_pos_n", "chase_pos_e", "chase_pos_d", "chase_vel_n", "chase_vel_e", "chase_vel_d",
    "chase_phi", "chase_theta", "chase_psi", "aspect_deg",
)  # fmt: skip
"""The rollout columns `label` reads."""


def joint_name(lead: bool, climb: bool) -> str:
    """Lead-Climb, Lead-Dive, Lag-Climb or Lag-Dive."""
    return f"{'Lead' if lead else 'Lag'}-{'Climb' if climb else 'Dive'}"


def _xyz(df: pd.DataFrame, prefix: str) -> np.ndarray:
    return df[[f"{prefix}_n", f"{prefix}_e", f"{prefix}_d"]].to_numpy(np.float64)


def lead(pursuit_deg: np.ndarray, aspect: np.ndarray, rule: str = "track") -> np.ndarray:
    """Lead (True) or Lag per step from the pursuit angle and the aspect, both deg."""
    if rule == "line_of_sight":
        return pursuit_deg > 0.0
    if rule != "track":
        raise ValueError(f"lead rule must be one of {LEAD_RULES}, got {rule!r}")
    return (pursuit_deg > 0.0) & (pursuit_deg < aspect)  # pure pursuit and parallel both Lag


def label(steps: pd.DataFrame, lead_rule: str = "track") -> pd.DataFrame:
    """The angles and boolean concepts of every step (rows with GEOMETRY_COLUMNS).

    The lead's own velocity makes the angle `aspect` with the line of sight, in the same plane
    as the pursuit angle: a nose at 0 points at the lead, at `aspect` it flies parallel.
    """
    nose = nose_vector(*(steps[f"chase_{a}"].to_numpy() for a in ("phi", "theta", "psi")))
    pursuit = pursuit_angle_deg(
        _xyz(steps, "lead_pos"), _xyz(steps, "lead_vel"), _xyz(steps, "chase_pos"), nose
    )
    gamma = flight_path_deg(_xyz(steps, "chase_vel"))
    return pd.DataFrame({
        "episode": steps["episode"].to_numpy(np.int64),
        "step": steps["step"].to_numpy(np.int64),
        "pursuit_angle_deg": pursuit,
        "flight_path_deg": gamma,
        "concept_lead": lead(pursuit, steps["aspect_deg"].to_numpy(), lead_rule),
        "concept_climb": gamma > 0.0,
    })  # fmt: skip
