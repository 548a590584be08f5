"""Labels: hand-built geometries with known concepts; splits by episode, stratified."""

import numpy as np
import pandas as pd
import pytest

from pipeline.concepts import label
from pipeline.config import LabelConfig
from pipeline.stages.labels import balance, split
from pipeline.tables.shared import SPLITS


def _rows(chase_vel, chase_euler, lead_pos=(1000.0, 500.0, 0.0), lead_vel=(600.0, 0.0, 0.0)):
    n = len(chase_vel)
    aspect = np.degrees(np.arctan2(lead_pos[1], lead_pos[0]))  # chase at the origin
    cols = {
        "episode": np.zeros(n, np.int64),
        "step": np.arange(n, dtype=np.int64),
        "aspect_deg": np.full(n, aspect),
    }
    for i, axis in enumerate("ned"):
        cols[f"lead_pos_{axis}"] = np.full(n, lead_pos[i])
        cols[f"lead_vel_{axis}"] = np.full(n, lead_vel[i])
        cols[f"chase_pos_{axis}"] = np.zeros(n)
        cols[f"chase_vel_{axis}"] = np.asarray(chase_vel, float)[:, i]
    for i, angle in enumerate(("phi", "theta", "psi")):
        cols[f"chase_{angle}"] = np.asarray(chase_euler, float)[:, i]
    return pd.DataFrame(cols)


def test_known_geometries():
    # Lead 1000 ft ahead and 500 ft right, flying north: the line of sight is los = 26.6 deg
    # right of north, and from the chase the lead moves leftwards across it. Nose due north
    # (parallel) is los ahead of the line of sight; nose 10 deg right of north points at the
    # lead's path ahead of the lead; nose at the lead is pure pursuit; nose 60 deg right of north
    # points behind the lead; nose 20 deg left of north diverges from the lead's path.
    los = np.degrees(np.arctan2(500.0, 1000.0))
    headings = [0.0, 10.0, los, 60.0, -20.0]
    euler = [(0, 0, np.radians(h)) for h in headings] + [(0, np.radians(10), 0)]
    vel = [(600, 0, -30), (600, 0, 30), (600, 0, 0), (600, 0, 0), (600, 0, 0), (590, 0, -104)]
    rows = _rows(vel, euler)
    out = label(rows)
    np.testing.assert_allclose(out["pursuit_angle_deg"][:5], [los - h for h in headings], atol=1e-9)
    # (Row 2 is pure pursuit only to rounding: its angle is ~1e-15, either side of the tie.)
    assert out["concept_lead"][[0, 1, 3, 4, 5]].tolist() == [False, True, False, False, False]
    literal = label(rows, lead_rule="line_of_sight")["concept_lead"]
    assert literal[[0, 1, 3, 4, 5]].tolist() == [True, True, False, True, True]
    np.testing.assert_allclose(
        out["flight_path_deg"][1], -np.degrees(np.arcsin(30 / np.hypot(600, 30)))
    )
    assert out["concept_climb"].tolist() == [True, False, False, False, False, True]


def _synthetic_labels(episodes=40, steps=50, seed=0):
    rng = np.random.default_rng(seed)
    frames = []
    for e in range(episodes):
        lead_share = rng.uniform(0.1, 0.9)
        frames.append(
            pd.DataFrame(
                {
                    "episode": e,
                    "step": np.arange(steps),
                    "concept_lead": rng.random(steps) < lead_share,
                    "concept_climb": rng.random(steps) < 0.5,
                }
            )
        )
    return pd.concat(frames, ignore_index=True)


def test_episode_split_keeps_flights_whole_and_balanced():
    labels = _synthetic_labels()
    labels["split"] = split(labels, LabelConfig())
    assert (labels.groupby("episode")["split"].nunique() == 1).all()
    shares = labels["split"].value_counts(normalize=True)
    assert set(shares.index) == set(SPLITS)
    assert abs(shares["test"] - 0.15) < 0.06 and abs(shares["val"] - 0.15) < 0.06
    table = balance(labels)
    overall = labels["concept_lead"].mean()
    for name in SPLITS:
        part = table[table["split"] == name]
        assert abs(part[part["concept_lead"]]["share"].sum() - overall) < 0.1
    again = split(labels, LabelConfig())
    pd.testing.assert_series_equal(labels["split"], again)


def test_sample_split_and_too_few_episodes():
    labels = _synthetic_labels(episodes=2)
    sample = split(labels, LabelConfig(split_by="sample"))
    assert labels.assign(split=sample).groupby("episode")["split"].nunique().max() == 3
    from pipeline.infra.cli import StageError

    with pytest.raises(StageError, match="2 episodes cannot fill 3 splits"):
        split(labels, LabelConfig())


def test_level_flight_is_unlabelled_for_climb_and_dive_inside_the_deadband():
    # Flight-path angles of -2, -0.4, 0, +0.3, +0.6 and +5 deg at 600 ft/s.
    gammas = np.array([-2.0, -0.4, 0.0, 0.3, 0.6, 5.0])
    vel = [(600 * np.cos(np.radians(g)), 0.0, -600 * np.sin(np.radians(g))) for g in gammas]
    rows = _rows(vel, [(0, 0, 0)] * len(gammas))
    out = label(rows, climb_deadband_deg=0.5)
    np.testing.assert_allclose(out["flight_path_deg"], gammas, atol=1e-9)
    assert out["labelled_climb"].tolist() == [True, False, False, False, True, True]
    assert out["concept_climb"].tolist() == [False, False, False, True, True, True]  # the sign
    assert out["labelled_lead"].all()
    assert label(rows)["labelled_climb"].all()  # deadband 0: the paper's rule, all labelled
    with pytest.raises(ValueError, match="climb_deadband_deg"):
        LabelConfig(climb_deadband_deg=-1.0)
