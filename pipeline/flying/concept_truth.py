"""eval/counterfactuals.parquet: test steps' concept counterfactuals, the frozen expert's answer
to each, and three estimates of that answer from the logged rows alone (issue 43).

`evaluate.counterfactual_steps` complete test-split steps are drawn; each is edited once per
pair (pipeline.flying.counterfactuals), observed by the env's own code, and answered by the
expert (`Backbone.act`); its truth is the expert's action on the step's observation minus its
action on the counterfactual one. The estimates (pipeline.flying.expert_effects) learn from the
complete training rows, matched on the covariates the stage matches on (the observations).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd
import torch

from aircraft.trail_env import ACTION_NAMES, OBSERVATION_NAMES, STATE_NAMES
from ccwnet import CCWNet, Dataset, TrainConfig
from ccwnet.explain import explain
from ccwnet.references import References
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
from pipeline.flying.expert_effects import ESTIMATORS, Pool, cosines, estimates, matched
from pipeline.infra.artifacts import read_table
from pipeline.tables.evaluate import CF_SENSITIVITY_SCHEMA, COUNTERFACTUALS_SCHEMA
from pipeline.tables.labels import LABEL_SCHEMA
from pipeline.tables.rollouts import read_rollouts
from pipeline.tables.splits import X_COLUMNS, Y_COLUMNS

__all__ = [
    "RUN_H6",
    "SENSITIVITY_ADDED",
    "ExpertAnswers",
    "RunInputs",
    "counterfactual_table",
    "draw_steps",
    "pool_of",
    "run_inputs",
    "score_run",
    "sensitivity_table",
    "truth_table",
]

_STATE_COLUMNS = [f"{who}_{s}" for who in ("lead", "chase") for s in STATE_NAMES]


def draw_steps(labels: pd.DataFrame, n: int, seed: int) -> np.ndarray:
    """Positions (in labels.parquet's order) of n complete test-split steps, drawn without
    replacement, in order."""
    complete = labels[list(LABELLED_COLUMNS)].all(axis=1) & (labels["split"] == "test")
    rows = np.flatnonzero(complete.to_numpy())
    take = min(n, len(rows))
    return np.sort(np.random.default_rng(seed).choice(rows, size=take, replace=False))


def pool_of(
    rollouts: pd.DataFrame, labels: pd.DataFrame, covariates: tuple[str, ...] = X_COLUMNS
) -> Pool:
    """The complete training rows, as the estimates learn from them (matched on covariates)."""
    mine = (labels[list(LABELLED_COLUMNS)].all(axis=1) & (labels["split"] == "train")).to_numpy()
    return Pool(
        rollouts.loc[mine, list(covariates)].to_numpy(np.float32),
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


class RunInputs(NamedTuple):
    """The counterfactuals made, as a run's explanation is scored against them (one row each)."""

    keys: pd.DataFrame
    """episode, step, pair and concept of each row."""
    data: Dataset
    """The factual steps (latent by the expert's layers, observations, treatment, action)."""
    z_cf: np.ndarray
    """(n, latent) the latent of each counterfactual observation."""
    concept: np.ndarray
    """(n,) the index (SPEC.names) of the concept each row's pair had: the one explained."""
    truth: np.ndarray
    """(n, A) the expert's answer, Δa_true."""


def run_inputs(table: pd.DataFrame, data: Path, backbone: Backbone) -> RunInputs | None:
    """What every run is scored on, from eval/counterfactuals.parquet (None: none made)."""
    made = table[table["skipped"] == ""].reset_index(drop=True)
    if made.empty:
        return None
    rollouts = read_rollouts(data / "rollouts.parquet", ["episode", "step", *X_COLUMNS])
    labels = read_table(
        data / "labels.parquet", LABEL_SCHEMA, ["episode", "step", *TREATMENT_COLUMNS]
    )
    found = made[["episode", "step"]].merge(
        rollouts.merge(labels, on=["episode", "step"]), on=["episode", "step"], how="left"
    )
    x = found[list(X_COLUMNS)].to_numpy(np.float32)
    cf_x = made[[f"cf_x_{n}" for n in OBSERVATION_NAMES]].to_numpy(np.float32)
    truth = made[[f"truth_{a}" for a in ACTION_NAMES]].to_numpy(np.float64)
    factual = Dataset.from_numpy(
        backbone.latent(x),
        x,
        found[list(TREATMENT_COLUMNS)].to_numpy(bool),
        backbone.act(x),
    )
    concept = np.array([SPEC.names.index(c) for c in made["concept"]])
    keys = made[["episode", "step", "pair", "concept"]]
    return RunInputs(keys, factual, backbone.latent(cf_x), concept, truth)


def score_run(
    model: CCWNet, cfg: TrainConfig, references: References, inputs: RunInputs
) -> tuple[dict[str, float], pd.DataFrame]:
    """H6 for one run: per counterfactual, the cosine with the expert's answer of the run's
    explanation (Da_j of the concept the row's pair had), of its IE_j target, and of its own
    response to the counterfactual observation; their means (RUN_H6 names)."""
    generator = torch.Generator().manual_seed(cfg.seed)
    ex = explain(model, inputs.data, cfg, references, generator)
    rows = torch.arange(len(inputs.concept))
    concept = torch.from_numpy(inputs.concept)
    with torch.no_grad():
        cf_y = torch.cat(
            [model(torch.from_numpy(z))[2] for z in np.array_split(inputs.z_cf, 8) if len(z)]
        )
    per_row = {
        "cos_da": ex.effects[rows, concept].double().numpy(),
        "cos_ie": ex.ie[rows, concept].double().numpy(),
        "cos_response": (ex.y_hat - cf_y).double().numpy(),
    }
    frame = inputs.keys.assign(**{k: cosines(v, inputs.truth) for k, v in per_row.items()})
    means = {
        name: float(np.nanmean(frame[col])) if frame[col].notna().any() else math.nan
        for name, col in RUN_H6.items()
    }
    return means, frame


RUN_H6 = {
    "cf_agreement": "cos_da",
    "cf_target_agreement": "cos_ie",
    "cf_response_agreement": "cos_response",
}
"""eval/metrics.parquet's H6 columns and the per-row cosines each averages."""


SENSITIVITY_ADDED = "lead_theta"
"""The covariate the stage does not match on that the sensitivity adds: the lead's pitch
attitude (logged with its state, never observed by the expert)."""


def sensitivity_table(profile: Profile, data: Path, table: pd.DataFrame) -> pd.DataFrame:
    """The matching estimate's agreement with the truth as its covariates change: all of the
    stage's, each left out in turn, and SENSITIVITY_ADDED added (CF_SENSITIVITY_SCHEMA rows per
    variant and concept): the empirical answer to "what if a confounder were missing"."""
    made = table[table["skipped"] == ""].reset_index(drop=True)
    if made.empty:
        return CF_SENSITIVITY_SCHEMA.empty()
    extra = SENSITIVITY_ADDED
    rollouts = read_rollouts(
        data / "rollouts.parquet", ["episode", "step", *X_COLUMNS, *Y_COLUMNS, extra]
    )
    labels = read_table(data / "labels.parquet", LABEL_SCHEMA)
    wide = (*X_COLUMNS, extra)
    pool = pool_of(rollouts, labels, wide)
    found = made[["episode", "step"]].merge(
        rollouts.merge(labels[["episode", "step", *TREATMENT_COLUMNS]], on=["episode", "step"]),
        on=["episode", "step"],
        how="left",
    )
    x, y = found[list(wide)].to_numpy(np.float32), found[list(Y_COLUMNS)].to_numpy(np.float64)
    treatment = found[list(TREATMENT_COLUMNS)].to_numpy(bool)
    truth = made[[f"truth_{a}" for a in ACTION_NAMES]].to_numpy()
    pair = np.array([SPEC.pair_names.index(p) for p in made["pair"]])
    base = list(range(len(X_COLUMNS)))
    variants = [("all", "", base)]
    variants += [
        (f"without_{n}", n, [k for k in base if k != i]) for i, n in enumerate(OBSERVATION_NAMES)
    ]
    variants.append((f"with_{SENSITIVITY_ADDED}", SENSITIVITY_ADDED, [*base, len(X_COLUMNS)]))
    match = (
        profile.matching.caliper,
        profile.matching.tau,
        profile.ccwnet.train.pool_size,
        profile.evaluate.counterfactual_seed,
    )
    rows = []
    for variant, covariate, cols in variants:
        guess = np.full_like(truth, np.nan)
        narrowed = pool._replace(x=np.ascontiguousarray(pool.x[:, cols]))
        for p in np.unique(pair):
            at = pair == p
            guess[at] = matched(narrowed, x[at][:, cols], treatment[at], y[at], int(p), match)
        scores = pd.DataFrame({"cos": cosines(guess, truth), "concept": made["concept"]})
        for concept, g in scores.groupby("concept", sort=False):
            cos = g["cos"].dropna()
            rows.append(
                {
                    "variant": variant,
                    "covariate": covariate,
                    "concept": concept,
                    "cos_mean": float(cos.mean()),
                    "cos_sd": float(cos.std(ddof=1)) if len(cos) > 1 else np.nan,
                    "n": len(cos),
                }
            )
    out = pd.DataFrame(rows)
    reference = out[out["variant"] == "all"].set_index("concept")["cos_mean"]
    out["shift"] = out["cos_mean"] - out["concept"].map(reference)
    return out[CF_SENSITIVITY_SCHEMA.names]


class ExpertAnswers:
    """The frozen expert's answer to a concept counterfactual at any step of one flight (the
    debrief asks it at each event): Δa_true of flipping a pair there, or why there is none."""

    def __init__(self, rows: pd.DataFrame, profile: Profile, backbone: Backbone) -> None:
        """rows: the flight as rollout rows (pipeline.flying.flights.episode_frame)."""
        self.steps = states_of(with_prev_aspect(rows))
        self.x = rows[list(X_COLUMNS)].to_numpy(np.float32)
        self.profile, self.backbone = profile, backbone

    def __call__(self, i: int, pair: int) -> tuple[np.ndarray | None, str]:
        cfg, rules = self.profile.evaluate, self.profile.labels
        edit = flip(
            self.steps[i],
            pair,
            rules.lead_rule,
            rules.climb_deadband_deg,
            cfg.counterfactual_margin_deg,
            cfg.counterfactual_max_turn_deg,
        )
        if edit.step is None:
            return None, edit.skipped
        both = np.stack([self.x[i], observe_step(edit.step, self.profile.env)])
        acts = self.backbone.act(both).astype(np.float64)
        return acts[0] - acts[1], ""
