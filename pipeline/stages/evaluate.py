"""Stage `evaluate`: offline test metrics, closed-loop cone checks and per-step explanations (`make evaluate`).

Closed loop: every wrapped policy (frozen backbone latent -> CCW-Net) and the frozen expert
itself fly the same held-out seeds (the expert stage's evaluation flights), full flights ->
eval/closed_loop.parquet, one row per policy and flight.

Offline, per run on the test split: imitation MSE, concept accuracies, mean active causal
alignment (IE_j matched against the training rows under the run's final model), per-concept
cosines, phi_mu and the overlap diagnostics -> eval/metrics.parquet (written last: the Make
target).

Explanations: for the runs of `evaluate.explain_seeds`, every step of their closed-loop flights
with its geometric concepts, the wrapper's concept scores and lengths, Da_j, and IE_j matched
against the same training references -> eval/flights.parquet.

H5 (beyond the paper): for the same runs, `evaluate.interventions` cases (flight, t0, concept
pair), the same for every run, each flown as a what-if from t0 for the window with the pair
swapped to its other concept, scored against the explanation at t0 and the factual flight
(`pipeline.flying.interventions`) -> eval/interventions.parquet.

H6's truth (beyond the paper): `evaluate.counterfactual_steps` test steps, each pair flipped by
a rotation of the chase's velocity and attitude, observed by the env's own code and answered
by the frozen expert, beside three estimates of that answer from the logged rows
(`pipeline.flying.concept_truth`) -> eval/counterfactuals.parquet.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pandas as pd

from aircraft.hand_plans import GENERATED
from pipeline.config import Profile
from pipeline.flying.backbone import Backbone
from pipeline.flying.concept_truth import (
    counterfactual_table,
    run_inputs,
    sensitivity_table,
    truth_table,
)
from pipeline.flying.evaluation import closed_loop, interventions, offline
from pipeline.infra.artifacts import read_table, staged_folder, write_table
from pipeline.infra.cli import stage_main
from pipeline.infra.cluster import connect
from pipeline.infra.provenance import read_profile, status, write_record
from pipeline.tables.ccwnet import RUNS_SCHEMA
from pipeline.tables.donors import splits_and_donors
from pipeline.tables.evaluate import (
    CF_EXPLAINED_SCHEMA,
    CF_SENSITIVITY_SCHEMA,
    CLOSED_LOOP_SCHEMA,
    COUNTERFACTUALS_SCHEMA,
    FLIGHTS_SCHEMA,
    INTERVENTIONS_SCHEMA,
    METRICS_SCHEMA,
)
from pipeline.tables.expert import EVAL_SCHEMA

__all__ = ["main"]


def resolve(profile: Profile, data: Path) -> tuple[Profile, list[int]]:
    """The profile as the earlier stages ran it (their task, seeds, latent layers and lead rule;
    this stage's own settings), and the held-out flight seeds the expert stage flew."""
    trained = read_profile(data / "expert" / "config.json", "expert", profile, ("env", "expert"))
    sampled = read_profile(data / "rollouts.json", "rollouts", profile, ("rollouts",))
    labelled = read_profile(data / "labels.json", "labels", profile, ("labels",))
    held_out = read_table(data / "expert" / "eval.parquet", EVAL_SCHEMA)
    mine = (held_out["policy"] == "expert") & (held_out["plan"] == GENERATED)
    seeds = sorted(int(s) for s in held_out.loc[mine, "seed"])
    resolved = replace(
        profile,
        env=trained.env,
        expert=trained.expert,
        rollouts=sampled.rollouts,
        labels=labelled.labels,
    )
    return resolved, seeds


def run(profile: Profile, data: Path) -> None:
    runs = read_table(data / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    splits_and_donors(data, profile.ccwnet.train.pool_size)  # fail early, before any flight
    connect(profile.evaluate.workers)
    resolved, seeds = resolve(profile, data)
    loop, kept = closed_loop(resolved, data, runs, seeds)
    expert = Backbone.load(
        data / "expert" / "policy.zip", resolved.expert, resolved.rollouts.latent_layers
    )
    truths = counterfactual_table(resolved, data, expert)
    leaning = sensitivity_table(resolved, data, truths)
    metrics, flights, explained = offline(
        data, runs, kept, seeds, resolved, run_inputs(truths, data, expert)
    )
    cases = interventions(resolved, data, runs, kept, flights, seeds)
    with staged_folder(data / "eval") as out:
        write_table(loop, out / "closed_loop.parquet", CLOSED_LOOP_SCHEMA)
        write_table(truths, out / "counterfactuals.parquet", COUNTERFACTUALS_SCHEMA)
        write_table(explained, out / "cf_explained.parquet", CF_EXPLAINED_SCHEMA)
        write_table(leaning, out / "cf_sensitivity.parquet", CF_SENSITIVITY_SCHEMA)
        write_table(flights, out / "flights.parquet", FLIGHTS_SCHEMA)
        write_table(cases, out / "interventions.parquet", INTERVENTIONS_SCHEMA)
        write_table(metrics, out / "metrics.parquet", METRICS_SCHEMA)
        write_record(profile, resolved, data, "evaluate", staged=out)
    print(
        f"evaluate: {len(metrics)} runs, {len(loop)} flights, {len(flights)} explained steps "
        f"-> {data / 'eval'}"
    )
    print(in_cone_table(loop))
    print(h5_table(cases))
    print(truth_table(truths))


def h5_table(cases: pd.DataFrame) -> str:
    if cases.empty:
        return "H5: no intervention cases flown"
    table = cases.groupby(["head", "regime"])[["cos_da", "cos_ie", "outcome_agrees"]].mean()
    return (
        "H5, mean over cases (action: cos(dy, -Da), cos(dy, -IE); outcome agrees):\n"
        + table.round(3).to_string()
    )


def in_cone_table(loop: pd.DataFrame) -> str:
    table = loop.groupby(["head", "regime"])["in_cone"].mean().round(3)
    return "closed-loop in-cone fraction (mean over runs and flights):\n" + table.to_string()


def show(profile: Profile, data: Path) -> None:
    """Print how the finished stage's outputs were made and their closed-loop figures."""
    print(status(profile, data, "evaluate"))
    print(in_cone_table(read_table(data / "eval" / "closed_loop.parquet", CLOSED_LOOP_SCHEMA)))
    print(h5_table(read_table(data / "eval" / "interventions.parquet", INTERVENTIONS_SCHEMA)))
    print(
        truth_table(read_table(data / "eval" / "counterfactuals.parquet", COUNTERFACTUALS_SCHEMA))
    )


def main(argv: list[str] | None = None) -> None:
    stage_main("evaluate", __doc__.splitlines()[0], run, show, argv)


if __name__ == "__main__":
    main()
