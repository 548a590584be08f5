"""The trail concepts: the pairs CCW-Net wraps, the four treatment groups, and the label rules.

Labels come from geometry alone (`aircraft.geometry`), per agent step:

- **Lead / Lag** from the pursuit angle, the nose's bearing off the line of sight towards where
  the lead is going. Rule `track` (the default): Lead iff 0 < pursuit angle < aspect, the nose
  pointing at the lead's path ahead of the lead; Lag otherwise (behind the lead, at it, or
  diverging from its path). Rule `line_of_sight`: Lead iff pursuit angle > 0, under which a
  chase flying parallel inside the cone is always Lead.
- **Climb / Dive** from the chase's flight-path angle: Climb iff it is > 0. With a deadband
  (`LabelConfig.climb_deadband_deg`) a step within that many degrees of level is unlabelled
  for the pair: a pilot calls it level flight, neither climbing nor diving. `concept_climb`
  keeps the sign there (the paper's rule, deadband 0) and `labelled_climb` says the pair is
  unlabelled, so CCW-Net gives it no concept loss, no treatment group and no alignment score.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from aircraft.geometry import flight_path_deg, nose_vector, pursuit_angle_deg
from aircraft.trail_env import state_index
from ccwnet import ConceptSpec

__all__ = [
    "GEOMETRY_COLUMNS",
    "JOINT_LABELS",
    "LABELLED_COLUMNS",
    "LEAD_RULES",
    "SPEC",
    "TREATMENT_COLUMNS",
    "climb_labelled",
    "joint_name",
    "label",
    "lead",
    "treatment_of",
]

SPEC = ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive")))
"""The trail concepts, pair by pair; the treatment is TREATMENT_COLUMNS, one per pair."""
TREATMENT_COLUMNS = ("concept_lead", "concept_climb")
"""Per pair, the boolean column that is True when the pair's first concept is active."""
LABELLED_COLUMNS = ("labelled_lead", "labelled_climb")
"""Per pair, the boolean column that is False where the pair is unlabelled (the deadband)."""
JOINT_LABELS = ((True, True), (True, False), (False, True), (False, False))
"""The four treatment groups as (Lead?, Climb?), in the order tables list them."""
LEAD_RULES = ("track", "line_of_sight")
"""The Lead/Lag rules `label` knows (see the module docstring)."""
GEOMETRY_COLUMNS = (
    "episode",
    "step",
    "lead_pos_n",
    "lead_pos_e",
    "lead_pos_d",
    "lead_vel_n",
    "lead_vel_e",
    "lead_vel_d",
    "chase_pos_n",
    "chase_pos_e",
    "chase_pos_d",
    "chase_vel_n",
    "chase_vel_e",
    "chase_vel_d",
    "chase_phi",
    "chase_theta",
    "chase_psi",
    "aspect_deg",
)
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


def _angles(
    lead_pos: np.ndarray,
    lead_vel: np.ndarray,
    chase_pos: np.ndarray,
    chase_vel: np.ndarray,
    chase_euler: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Pursuit angle and flight-path angle, deg, of (N, 3) vectors and (N, 3) Euler angles.

    The lead's own velocity makes the angle `aspect` with the line of sight, in the same plane
    as the pursuit angle: a nose at 0 points at the lead, at `aspect` it flies parallel.
    """
    nose = nose_vector(*chase_euler.T)
    return pursuit_angle_deg(lead_pos, lead_vel, chase_pos, nose), flight_path_deg(chase_vel)


def climb_labelled(gamma_deg: np.ndarray, deadband_deg: float = 0.0) -> np.ndarray:
    """Whether Climb/Dive is labelled at each flight-path angle, deg: outside the deadband."""
    return np.abs(gamma_deg) > deadband_deg if deadband_deg > 0.0 else np.ones(len(gamma_deg), bool)


def label(
    steps: pd.DataFrame, lead_rule: str = "track", climb_deadband_deg: float = 0.0
) -> pd.DataFrame:
    """The angles, boolean concepts and labelled pairs of every step (rows with GEOMETRY_COLUMNS)."""
    euler = steps[[f"chase_{a}" for a in ("phi", "theta", "psi")]].to_numpy(np.float64)
    pursuit, gamma = _angles(
        _xyz(steps, "lead_pos"),
        _xyz(steps, "lead_vel"),
        _xyz(steps, "chase_pos"),
        _xyz(steps, "chase_vel"),
        euler,
    )
    return pd.DataFrame(
        {
            "episode": steps["episode"].to_numpy(np.int64),
            "step": steps["step"].to_numpy(np.int64),
            "pursuit_angle_deg": pursuit,
            "flight_path_deg": gamma,
            "concept_lead": lead(pursuit, steps["aspect_deg"].to_numpy(), lead_rule),
            "concept_climb": gamma > 0.0,
            "labelled_lead": np.ones(len(steps), bool),
            "labelled_climb": climb_labelled(gamma, climb_deadband_deg),
        }
    )


def treatment_of(
    lead_state: np.ndarray, chase_state: np.ndarray, aspect: np.ndarray, lead_rule: str = "track"
) -> np.ndarray:
    """(N, P) treatment (TREATMENT_COLUMNS) of (N, STATE_NAMES) states and their aspect, deg:
    the same labels `label` gives, for states read straight from a flight."""
    lead_state, chase_state = np.atleast_2d(lead_state), np.atleast_2d(chase_state)
    pos, vel, euler = (
        state_index("pos_n", "pos_e", "pos_d"),
        state_index("vel_n", "vel_e", "vel_d"),
        state_index("phi", "theta", "psi"),
    )
    pursuit, gamma = _angles(
        lead_state[:, pos],
        lead_state[:, vel],
        chase_state[:, pos],
        chase_state[:, vel],
        chase_state[:, euler],
    )
    return np.stack([lead(pursuit, np.atleast_1d(aspect), lead_rule), gamma > 0.0], axis=1)
