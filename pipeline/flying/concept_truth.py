"""eval/counterfactuals.parquet: test steps' concept counterfactuals, the frozen expert's answer
to each, and three estimates of that answer from the logged rows alone (issue 43).

`evaluate.counterfactual_steps` complete test-split steps are drawn; each is edited once per
pair (pipeline.flying.counterfactuals), observed by the env's own code, and answered by the
expert (`Backbone.act`); its truth is the expert's action on the step's observation minus its
action on the counterfactual one. The estimates (pipeline.flying.expert_effects) learn from the
complete training rows, matched on the covariates the stage matches on (the observations).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from aircraft.trail_env import ACTION_NAMES, OBSERVATION_NAMES, STATE_NAMES
from pipeline.concepts import LABELLED_COLUMNS, SPEC, TREATMENT_COLUMNS
from pipeline.config import Profile
from pipeline.flying.backbone import Backbone
from pipeline.flying.counterfactuals import (
    flip,
    observe_step,
    state_vector,
    states_of,
    with_prev_aspect,
)
from pipeline.flying.expert_effects import ESTIMATORS, Pool, cosines, estimates
from pipeline.infra.artifacts import read_table
from pipeline.tables.evaluate import COUNTERFACTUALS_SCHEMA
from pipeline.tables.labels import LABEL_SCHEMA
from pipeline.tables.rollouts import read_rollouts
from pipeline.tables.splits import X_COLUMNS, Y_COLUMNS

__all__ = ["counterfactual_table", "draw_steps", "pool_of", "truth_table"]

_STATE_COLUMNS = [f"{who}_{s}" for who in ("lead", "chase") for s in STATE_NAMES]


def draw_steps(labels: pd.DataFrame, n: int, seed: int) -> np.ndarray:
    """Positions (in labels.parquet's order) of n complete test-split steps, drawn without
    replacement, in order."""
    complete = labels[list(LABELLED_COLUMNS)].all(axis=1) & (labels["split"] == "test")
    rows = np.flatnonzero(complete.to_numpy())
    take = min(n, len(rows))
    return np.sort(np.random.default_rng(seed).choice(rows, size=take, replace=False))


def pool_of(rollouts: pd.DataFrame, labels: pd.DataFrame) -> Pool:
    """The complete training rows, as the estimates learn from them."""
    mine = (labels[list(LABELLED_COLUMNS)].all(axis=1) & (labels["split"] == "train")).to_numpy()
    return Pool(
        rollouts.loc[mine, list(X_COLUMNS)].to_numpy(np.float32),
        labels.loc[mine, list(TREATMENT_COLUMNS)].to_numpy(bool),
        rollouts.loc[mine, list(Y_COLUMNS)].to_numpy(np.float64),
    )


def counterfactual_table(profile: Profile, data: Path, backbone: Backbone) -> pd.DataFrame:
    """One row per (drawn test step, pair): COUNTERFACTUALS_SCHEMA (profile: as the earlier
    stages ran it, their task and labelling rule)."""
    cfg, rules = profile.evaluate, profile.labels
    if cfg.counterfactual_steps == 0:
        return COUNTERFACTUALS_SCHEMA.empty()
    columns = ["episode", "step", "aspect_deg", *_STATE_COLUMNS, *X_COLUMNS, *Y_COLUMNS]
    rollouts = with_prev_aspect(read_rollouts(data / "rollouts.parquet", columns))
    labels = read_table(data / "labels.parquet", LABEL_SCHEMA)
    chosen = draw_steps(labels, cfg.counterfactual_steps, cfg.counterfactual_seed)
    rows, treatment = rollouts.iloc[chosen], labels.iloc[chosen][list(TREATMENT_COLUMNS)]
    steps, x = states_of(rows), rows[list(X_COLUMNS)].to_numpy(np.float32)
    treatment, y = treatment.to_numpy(bool), rows[list(Y_COLUMNS)].to_numpy(np.float32)
    pool, factual = pool_of(rollouts, labels), backbone.act(x)
    match = (
        profile.matching.caliper,
        profile.matching.tau,
        profile.ccwnet.train.pool_size,
        cfg.counterfactual_seed,
    )
    frames = []
    for pair, (first, second) in enumerate(SPEC.pairs):
        edits = [
            flip(
                s,
                pair,
                rules.lead_rule,
                rules.climb_deadband_deg,
                cfg.counterfactual_margin_deg,
                cfg.counterfactual_max_turn_deg,
            )
            for s in steps
        ]
        made = np.array([e.step is not None for e in edits])
        cf_x = np.full_like(x, np.nan)
        cf_chase = np.full((len(steps), len(STATE_NAMES)), np.nan)
        for i in np.flatnonzero(made):
            cf_x[i] = observe_step(edits[i].step, profile.env)
            cf_chase[i] = state_vector(edits[i].step.chase)
        cf_y = np.full_like(y, np.nan)
        if made.any():
            cf_y[made] = backbone.act(cf_x[made])
        truth = factual.astype(np.float64) - cf_y.astype(np.float64)
        effects = estimates(pool, x, treatment, y, pair, match)
        frame = pd.DataFrame(
            {
                "episode": rows["episode"].to_numpy(np.int64),
                "step": rows["step"].to_numpy(np.int64),
                "pair": SPEC.pair_names[pair],
                "concept": np.where(treatment[:, pair], first, second),
                "skipped": [e.skipped for e in edits],
                "turn_deg": [e.angle_deg for e in edits],
                "other_moved": [e.other_moved for e in edits],
                **{f"cf_chase_{s}": cf_chase[:, k] for k, s in enumerate(STATE_NAMES)},
                **{f"cf_x_{n}": cf_x[:, k] for k, n in enumerate(OBSERVATION_NAMES)},
                **{f"y_{a}": y[:, k] for k, a in enumerate(ACTION_NAMES)},
                **{f"cf_y_{a}": cf_y[:, k] for k, a in enumerate(ACTION_NAMES)},
                **{f"truth_{a}": truth[:, k] for k, a in enumerate(ACTION_NAMES)},
                **{
                    f"{e}_{a}": effects[e][:, k]
                    for e in ESTIMATORS
                    for k, a in enumerate(ACTION_NAMES)
                },
            }
        )
        frames.append(frame)
    table = pd.concat(frames, ignore_index=True)
    return table.sort_values(["episode", "step", "pair"], kind="stable", ignore_index=True)[
        COUNTERFACTUALS_SCHEMA.names
    ]


def truth_table(table: pd.DataFrame) -> str:
    """Each estimate against the expert's own answer, per concept: the mean cosine over the
    counterfactuals made, as text (what the stage prints)."""
    made = table[table["skipped"] == ""]
    if made.empty:
        return "H6: no concept counterfactuals made"
    truth = made[[f"truth_{a}" for a in ACTION_NAMES]].to_numpy()
    scores = pd.DataFrame(
        {e: cosines(made[[f"{e}_{a}" for a in ACTION_NAMES]].to_numpy(), truth) for e in ESTIMATORS}
    ).assign(concept=made["concept"].to_numpy())
    counts = table.groupby("pair")["skipped"].apply(lambda s: int((s == "").sum()))
    return (
        f"H6: estimates against the expert's counterfactuals, mean cos over "
        f"{', '.join(f'{n} {p}' for p, n in counts.items())} made ({len(made)} of {len(table)}):\n"
        + scores.groupby("concept")[list(ESTIMATORS)].mean().round(3).to_string()
    )
