"""The evaluate stage's work: every policy on the held-out flights, each run's test metrics and
explanations (H6's among them), and H5's intervention cases, fanned out over workers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from ccwnet import Dataset, load_model
from ccwnet.donors import Donors
from ccwnet.explain import final_references, held_out_metrics
from pipeline.config import Profile
from pipeline.flying.backbone import Backbone
from pipeline.flying.concept_truth import RUN_H6, RunInputs, score_run
from pipeline.flying.explained import explain_frame, flight_frame
from pipeline.flying.flights import Flight, FlightPool, Pilot, Sortie
from pipeline.flying.interventions import (
    CaseJob,
    case_kit,
    draw_cases,
    fly_cases,
    score_cases,
    targets_of,
)
from pipeline.flying.wrapped import WrappedPolicy, load_run
from pipeline.infra.artifacts import ArtifactError, require
from pipeline.infra.cluster import fan_out
from pipeline.tables.donors import splits_and_donors
from pipeline.tables.evaluate import (
    CF_EXPLAINED_SCHEMA,
    CLOSED_LOOP_SCHEMA,
    FLIGHTS_SCHEMA,
    INTERVENTIONS_SCHEMA,
    METRICS_SCHEMA,
)
from pipeline.tables.rollouts import latent_width
from pipeline.tables.shared import EXPERT_RUN, RunKey

__all__ = ["Kept", "closed_loop", "interventions", "offline", "run_keys"]

Kept = dict[tuple[RunKey, int], Flight]
"""The flights to explain, by (run, flight seed)."""


def run_keys(runs: pd.DataFrame) -> list[RunKey]:
    """The runs of runs.parquet, in its order."""
    return [RunKey(r.head, r.regime, int(r.seed)) for r in runs.itertuples()]


def closed_loop(
    profile: Profile, data: Path, runs: pd.DataFrame, seeds: list[int]
) -> tuple[pd.DataFrame, Kept]:
    """Every wrapped policy and the expert on the same held-out flights, in profile.env; also
    the flights of the runs to explain (seeds in profile.evaluate.explain_seeds)."""
    backbone = Backbone.load(
        data / "expert" / "policy.zip", profile.expert, profile.rollouts.latent_layers
    )
    width = latent_width(data / "rollouts.parquet")
    if width != backbone.latent_dim:
        raise ArtifactError(
            data / "rollouts.parquet",
            f"holds latents of width {width}, the expert's are {backbone.latent_dim}",
            "rollouts",
        )
    pilots: dict[RunKey, Pilot] = {EXPERT_RUN: backbone}
    for key, path in zip(run_keys(runs), runs["path"], strict=True):
        pilots[key] = WrappedPolicy(backbone, *load_run(data, key, path, backbone))
    jobs = [(key, seed) for key in pilots for seed in seeds]
    explained = set(profile.evaluate.explain_seeds)
    rows, kept = [], {}
    with FlightPool(profile.env, profile.evaluate.workers) as pool:
        flights = pool.map(Sortie(seed=seed, backbone=pilots[key]) for key, seed in jobs)
        bar = tqdm(flights, total=len(jobs), desc="evaluate: flights", unit="flight")
        for (key, seed), flight in zip(jobs, bar, strict=True):
            summary = {k: v for k, v in flight.summary.items() if k not in ("seed", "episode")}
            rows.append({**key._asdict(), "flight_seed": seed, **summary})
            if key != EXPERT_RUN and key.seed in explained:
                kept[(key, seed)] = flight
    return pd.DataFrame(rows)[CLOSED_LOOP_SCHEMA.names], kept


def _evaluate_run(
    inputs: tuple[dict[str, Dataset], Donors],
    job: tuple[Path, pd.DataFrame | None, np.ndarray | None, RunInputs | None],
) -> tuple[dict, pd.DataFrame | None, pd.DataFrame | None]:
    """One run's test metrics (H6's among them), the explanations of its kept flights (None if
    none) and its explanation of each concept counterfactual (None if none).

    job: the run's model file, the kept flights' steps (flight_frame) and their latents, and the
    counterfactuals to score it on.
    """
    torch.set_num_threads(1)
    splits, donors = inputs
    path, frame, z, truths = job
    model, cfg = load_model(path)
    references = final_references(model, cfg, splits["train"])  # for the test rows and flights
    metrics = held_out_metrics(model, cfg, splits["train"], splits["test"], references, donors.test)
    scored = None
    if truths is not None:
        h6, scored = score_run(model, cfg, references, truths)
        metrics.update(h6)
    if frame is None:
        return metrics, None, scored
    return metrics, explain_frame(model, cfg, frame, z, references), scored


def offline(
    data: Path,
    runs: pd.DataFrame,
    kept: Kept,
    seeds: list[int],
    profile: Profile,
    truths: RunInputs | None,
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """One row of test metrics per run, the per-step explanations of the kept flights, and every
    run's explanation of each concept counterfactual."""
    keys, jobs = run_keys(runs), []
    for key, path in zip(keys, runs["path"], strict=True):
        model = require(data / path / "model.pt", "ccwnet")
        flights = [kept[(key, seed)] for seed in seeds if (key, seed) in kept]
        if not flights:
            jobs.append((model, None, None, truths))
            continue
        frame = pd.concat([flight_frame(f, profile.labels) for f in flights], ignore_index=True)
        jobs.append((model, frame, np.concatenate([f.trace["z"] for f in flights]), truths))
    rows, explained, scored = [], [], []
    results = fan_out(
        _evaluate_run,
        jobs,
        profile.evaluate.workers,
        "evaluate: runs",
        "run",
        make_state=splits_and_donors,
        args=(data, profile.ccwnet.train.pool_size),
    )
    for key, (metrics, frame, cf) in zip(keys, results, strict=True):
        rows.append({**{k: np.nan for k in RUN_H6}, **key._asdict(), **metrics})
        if frame is not None:
            explained.append(frame.assign(**key._asdict()))
        if cf is not None:
            scored.append(cf.assign(**key._asdict()))
    flights = pd.concat(explained, ignore_index=True) if explained else FLIGHTS_SCHEMA.empty()
    cf = pd.concat(scored, ignore_index=True) if scored else CF_EXPLAINED_SCHEMA.empty()
    return (
        pd.DataFrame(rows)[METRICS_SCHEMA.names],
        flights[FLIGHTS_SCHEMA.names],
        cf[CF_EXPLAINED_SCHEMA.names],
    )


_CASES_PER_JOB = 25


def interventions(
    profile: Profile,
    data: Path,
    runs: pd.DataFrame,
    kept: Kept,
    flights: pd.DataFrame,
    seeds: list[int],
) -> pd.DataFrame:
    """H5's cases flown for every explained run, scored (INTERVENTIONS_SCHEMA rows)."""
    cfg, env = profile.evaluate, profile.env
    if cfg.interventions == 0 or not kept:
        return INTERVENTIONS_SCHEMA.empty()
    window = round(cfg.intervention_window_s * env.agent_hz)
    cases = draw_cases(
        seeds, cfg.interventions, window, env.max_steps, env.agent_hz, cfg.intervention_seed
    )
    jobs, parts = [], []
    for key, path in zip(run_keys(runs), runs["path"], strict=True):
        mine = {s: kept[(key, s)] for s in seeds if (key, s) in kept}
        if not mine:
            continue
        # A case needs the factual flight to last through its window to compare against it.
        usable = [
            c
            for c in cases
            if c.flight_seed in mine and mine[c.flight_seed].summary["steps"] > c.step + window
        ]
        explained = flights[
            (flights["head"] == key.head)
            & (flights["regime"] == key.regime)
            & (flights["seed"] == key.seed)
        ]
        targets = targets_of(usable, explained)
        prefixes = {s: f.trace["flown"] for s, f in mine.items()}
        for i in range(0, len(usable), _CASES_PER_JOB):
            chunk = slice(i, i + _CASES_PER_JOB)
            jobs.append(
                CaseJob(
                    data / path / "model.pt",
                    data / "expert" / "policy.zip",
                    profile.expert,
                    profile.rollouts.latent_layers,
                    profile.labels.lead_rule,
                    window,
                    usable[chunk],
                    targets[chunk],
                    prefixes,
                )
            )
            parts.append((key, usable[chunk], mine, explained))
    flown = fan_out(
        fly_cases,
        jobs,
        cfg.workers,
        "evaluate: H5 interventions",
        "job",
        make_state=case_kit,
        args=(data, env),
    )
    frames = [
        score_cases(key, chunk, out, mine, explained, window)
        for (key, chunk, mine, explained), out in zip(parts, flown, strict=True)
    ]
    return pd.concat(frames, ignore_index=True)[INTERVENTIONS_SCHEMA.names]
