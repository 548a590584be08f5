"""Explained flights: a flight's steps with their labels and explanations (eval/flights.parquet
rows), and which flight a report or a debrief shows by default."""

from __future__ import annotations

import numpy as np
import pandas as pd
import torch

from aircraft.trail_env import ACTION_NAMES
from ccwnet import CCWNet, Dataset, Explanation, TrainConfig
from ccwnet.explain import explain
from ccwnet.references import References
from pipeline.concepts import LABELLED_COLUMNS, SPEC, TREATMENT_COLUMNS, label
from pipeline.config import LabelConfig
from pipeline.flying.flights import Flight, episode_frame
from pipeline.tables.evaluate import POSITION_COLUMNS
from pipeline.tables.splits import X_COLUMNS

__all__ = ["explain_frame", "explanation_columns", "flight_frame", "track_flight"]


def flight_frame(flight: Flight, rules: LabelConfig) -> pd.DataFrame:
    """A flown flight's steps with their geometric labels under the profile's label rules, and
    the observations x_* (which flights.parquet leaves out) for the estimates."""
    steps = episode_frame(flight)
    labels = label(steps, rules.lead_rule, rules.climb_deadband_deg)
    out = steps[
        [
            "step",
            "t_s",
            *POSITION_COLUMNS,
            "range_ft",
            "aspect_deg",
            "in_cone",
            *(f"a_{n}" for n in ACTION_NAMES),
            *X_COLUMNS,
        ]
    ].copy()
    out.insert(0, "flight_seed", np.int64(flight.summary["seed"]))
    for col in ("pursuit_angle_deg", "flight_path_deg", *TREATMENT_COLUMNS, *LABELLED_COLUMNS):
        out[col] = labels[col].to_numpy()
    return out


def explanation_columns(explained: Explanation) -> dict[str, np.ndarray]:
    """An Explanation's per-step columns of flights.parquet."""
    ex = {k: v.numpy() for k, v in explained._asdict().items() if k != "diagnostics"}
    cols = {f"score_{p}": ex["scores"][:, i] for i, p in enumerate(SPEC.pair_names)}
    for j, n in enumerate(SPEC.names):
        cols[f"len_{n}"] = ex["lengths"][:, j]
        for k, a in enumerate(ACTION_NAMES):
            cols[f"da_{n}_{a}"] = ex["effects"][:, j, k]
            cols[f"ie_{n}_{a}"] = ex["ie"][:, j, k]
    for j, n in enumerate(SPEC.names):
        cols[f"cos_{n}"] = np.where(ex["active"][:, j], ex["cos"][:, j], np.nan)
    cols["phi_mu"] = ex["phi_mu"]
    return {k: np.asarray(v, np.float64) for k, v in cols.items()}


def explain_frame(
    model: CCWNet, cfg: TrainConfig, frame: pd.DataFrame, z: np.ndarray, references: References
) -> pd.DataFrame:
    """`flight_frame` rows (with their latents z) and their explanation columns, IE matched
    against references with draws seeded by the run's seed."""
    steps = Dataset.from_numpy(
        z,
        frame[list(X_COLUMNS)].to_numpy(),
        frame[list(TREATMENT_COLUMNS)].to_numpy(),
        frame[[f"a_{n}" for n in ACTION_NAMES]].to_numpy(),
        labelled=frame[list(LABELLED_COLUMNS)].to_numpy(),
    )
    explained = explain(model, steps, cfg, references, torch.Generator().manual_seed(cfg.seed))
    return frame.assign(**explanation_columns(explained))


def track_flight(flights: pd.DataFrame, requested: int = -1) -> int:
    """The explained flight a report or debrief shows: `requested` if >= 0 (ValueError if it
    was not explained), else a typical flight with violations: the median one, by the causal
    wrappers' steps outside the cone, of the explained flights that have any (the worst is
    usually lost by every policy, the expert too)."""
    causal = flights[flights["regime"] == "causal"]
    if requested >= 0:
        if requested not in set(causal["flight_seed"]):
            raise ValueError(f"flight {requested} was not explained by evaluate")
        return requested
    outside = (~causal["in_cone"]).groupby(causal["flight_seed"]).sum().sort_values(kind="stable")
    some = outside[outside > 0]
    pool = some if len(some) else outside
    return int(pool.index[(len(pool) - 1) // 2])
