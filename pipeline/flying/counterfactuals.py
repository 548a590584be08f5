"""Concept counterfactuals of logged steps, observed by the env's own code (issue 43, H6).

A logged step holds both aircraft's states (rollouts.parquet's `lead_<s>`, `chase_<s>`) and
what the expert saw (`x_<name>`). `states_of` rebuilds the two `AircraftState`s and the env's
other inputs from a row, and `aircraft.trail_env.observe` turns them back into the observation
the env returned, bit for bit. A concept counterfactual edits the chase's state and observes it
with the same function, so that everything that follows from the edit (body-axis relative
position and velocity, range rate, bank, flight-path angle) follows from it.

The edit is a rotation of the chase's velocity and attitude together about the chase's own
position (so angle of attack and sideslip, the velocity in body axes, are kept). It is the
smallest rotation that flips one pair's label by the project's labelling rule
(`pipeline.concepts.label`) and lands `margin_deg` past the boundary:

- Lead <-> Lag: about the normal of the plane in which the pursuit angle is measured (the line of
  sight and the lead's motion across it), which turns the nose's bearing by exactly the
  rotation's angle: to `margin_deg` behind the line of sight or past the lead's path (Lead ->
  Lag), or into the window between them (Lag -> Lead).
- Climb <-> Dive: about the horizontal axis across the velocity, by twice the flight-path angle:
  gamma -> -gamma, only where -gamma is `margin_deg` outside the deadband.

Held: both positions, the chase's speed, height, load factor, roll rate and angle of attack, the
lead's whole state, the control targets and the previous step's aspect.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pandas as pd

from aircraft.f16 import AircraftState
from aircraft.frames import dcm_to_euler, euler_to_dcm
from aircraft.geometry import aspect_deg, flight_path_deg, range_ft
from aircraft.trail_env import OBSERVATIONS, STATE_NAMES, TrailConfig, observe
from pipeline.concepts import climb_labelled, treatment_of
from pipeline.tables.evaluate import CF_SKIPS as SKIPS

__all__ = [
    "SKIPS",
    "Edit",
    "Step",
    "flip",
    "observe_step",
    "rotation",
    "state_vector",
    "states_of",
    "with_prev_aspect",
]

_SCALE = {o.name: o.scale for o in OBSERVATIONS}


class Step(NamedTuple):
    """What the env observes a step from: both states, the aspect one step before and the
    chase's (load factor, roll rate) targets."""

    lead: AircraftState
    chase: AircraftState
    prev_aspect: float
    targets: tuple[float, float]


def _state(row: dict, who: str, roll_rate: float, alpha: float) -> AircraftState:
    s = {n: float(row[f"{who}_{n}"]) for n in STATE_NAMES}
    euler = np.array((s["phi"], s["theta"], s["psi"]))
    return AircraftState(
        pos=np.array((s["pos_n"], s["pos_e"], s["pos_d"])),
        vel=np.array((s["vel_n"], s["vel_e"], s["vel_d"])),
        euler=euler,
        alt_ft=s["alt_ft"],
        vt_fps=s["vt_fps"],
        nz=s["nz"],
        p_rps=roll_rate,
        alpha_rad=alpha,
        fuel_lbs=0.0,
        body_to_frame=euler_to_dcm(*euler),
    )


def with_prev_aspect(rows: pd.DataFrame) -> pd.DataFrame:
    """rows (whole episodes, in step order) with `prev_aspect_deg`: the aspect one step before
    (the step's own at step 0, as the env starts)."""
    before = rows.groupby("episode", sort=False)["aspect_deg"].shift(1)
    # One concatenation: a table read column by column is one block per column, and adding a
    # column to it one insert at a time is what pandas warns about.
    return pd.concat([rows, before.fillna(rows["aspect_deg"]).rename("prev_aspect_deg")], axis=1)


def states_of(rows: pd.DataFrame) -> list[Step]:
    """The Step of each logged row (rollouts.parquet's columns, with `prev_aspect_deg`:
    with_prev_aspect): states from the state columns; the roll rates, angle of attack and
    targets, which no state column holds, from the observation the env computed them into."""
    x = lambda row, name: float(row[f"x_{name}"]) * _SCALE[name]  # noqa: E731
    out = []
    for row in rows.to_dict("records"):
        before = float(row["prev_aspect_deg"])
        out.append(
            Step(
                _state(row, "lead", x(row, "lead_roll_rate"), 0.0),
                _state(row, "chase", x(row, "roll_rate"), x(row, "alpha")),
                before,
                (x(row, "cmd_load_factor") + 1.0, x(row, "cmd_roll_rate")),
            )
        )
    return out


def observe_step(step: Step, config: TrailConfig) -> np.ndarray:
    """The observation the env returns for a Step (aircraft.trail_env.observe)."""
    L, C = step.lead, step.chase
    return observe(
        L,
        C,
        float(range_ft(L.pos, C.pos)),
        float(aspect_deg(L.pos, L.vel, C.pos)),
        step.prev_aspect,
        step.targets,
        config,
    )


def state_vector(state: AircraftState) -> np.ndarray:
    """The state as rollouts.parquet logs it (STATE_NAMES order)."""
    return np.array((*state.pos, *state.vel, *state.euler, state.alt_ft, state.vt_fps, state.nz))


def rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """The rotation matrix of angle_rad about the unit axis (right hand, Rodrigues)."""
    x, y, z = axis
    k = np.array(((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0)))
    return np.eye(3) + math.sin(angle_rad) * k + (1.0 - math.cos(angle_rad)) * (k @ k)


def _rotated(chase: AircraftState, turn: np.ndarray) -> AircraftState:
    """The chase with its velocity and attitude turned together (its body-axis velocity, hence
    angle of attack and sideslip, unchanged)."""
    dcm = turn @ chase.body_to_frame
    return chase._replace(vel=turn @ chase.vel, body_to_frame=dcm, euler=dcm_to_euler(dcm))


class Edit(NamedTuple):
    """A counterfactual of one step for one pair, or why there is none."""

    step: Step | None
    """The edited Step (None when skipped)."""
    angle_deg: float
    """The rotation's angle, deg (signed about its axis; NaN when skipped)."""
    skipped: str
    """'' or one of SKIPS."""
    other_moved: bool = False
    """The edit moved the other pair's label too."""


def _labels(step: Step, rule: str, deadband_deg: float) -> tuple[bool, bool, bool]:
    """(Lead?, Climb?, Climb/Dive labelled?) of a Step, by the labelling rule on its states."""
    L, C = step.lead, step.chase
    aspect = np.array([aspect_deg(L.pos, L.vel, C.pos)])
    is_lead, climb = treatment_of(state_vector(L), state_vector(C), aspect, rule)[0]
    labelled = climb_labelled(np.array([flight_path_deg(C.vel)]), deadband_deg)[0]
    return bool(is_lead), bool(climb), bool(labelled)


def _lead_lag(step: Step, rule: str, margin: float, limit: float) -> Edit:
    L, C = step.lead, step.chase
    los = L.pos - C.pos
    los = los / np.linalg.norm(los)
    across = L.vel / np.linalg.norm(L.vel)
    across = across - (across @ los) * los
    if np.linalg.norm(across) <= 1e-6:
        return Edit(None, math.nan, "lead_along_line_of_sight")
    across = across / np.linalg.norm(across)
    nose = C.body_to_frame[:, 0]
    pursuit = math.degrees(math.atan2(nose @ across, nose @ los))
    aspect = float(aspect_deg(L.pos, L.vel, C.pos))
    window = (0.0, aspect if rule == "track" else math.inf)
    if window[0] < pursuit < window[1]:  # Lead -> Lag: the nearer edge of the window
        targets = [-margin] + ([aspect + margin] if rule == "track" else [])
    elif window[1] - window[0] <= 2 * margin:
        return Edit(None, math.nan, "window_narrower_than_margin")
    else:  # Lag -> Lead: into the window, margin inside its nearer edge
        targets = [margin if pursuit <= 0.0 else window[1] - margin]
    delta = min((t - pursuit for t in targets), key=abs)
    if abs(delta) > limit:
        return Edit(None, math.nan, "beyond_rotation_limit")
    axis = np.cross(los, across)  # turning about it moves the nose from los towards across
    return Edit(step._replace(chase=_rotated(C, rotation(axis, math.radians(delta)))), delta, "")


def _climb_dive(step: Step, deadband: float, margin: float, limit: float) -> Edit:
    vel = step.chase.vel
    gamma = float(flight_path_deg(vel))
    if abs(gamma) < deadband + margin:
        return Edit(None, math.nan, "within_margin_of_level")
    if 2 * abs(gamma) > limit:
        return Edit(None, math.nan, "beyond_rotation_limit")
    axis = np.cross(vel, (0.0, 0.0, 1.0))  # horizontal, across the velocity
    if np.linalg.norm(axis) <= 1e-6 * np.linalg.norm(vel):
        return Edit(None, math.nan, "vertical_velocity")
    axis = axis / np.linalg.norm(axis)  # a positive turn about it pitches the velocity down
    turn = rotation(axis, math.radians(2 * gamma))
    return Edit(step._replace(chase=_rotated(step.chase, turn)), 2 * gamma, "")


def flip(
    step: Step,
    pair: int,
    rule: str,
    deadband_deg: float,
    margin_deg: float,
    limit_deg: float,
) -> Edit:
    """The counterfactual of a Step that flips pair 0 (Lead/Lag) or 1 (Climb/Dive) by the
    labelling rule, margin_deg past the boundary, with a rotation of at most limit_deg; the
    result's labels are checked by the rule itself."""
    if pair == 0:
        edit = _lead_lag(step, rule, margin_deg, limit_deg)
    else:
        edit = _climb_dive(step, deadband_deg, margin_deg, limit_deg)
    if edit.step is None:
        return edit
    before = _labels(step, rule, deadband_deg)
    after = _labels(edit.step, rule, deadband_deg)
    if before[pair] == after[pair] or (pair == 1 and not after[2]):
        return Edit(None, math.nan, "label_did_not_flip")
    other = 1 - pair
    moved = before[other] != after[other] or (other == 1 and before[2] != after[2])
    return edit._replace(other_moved=moved)
