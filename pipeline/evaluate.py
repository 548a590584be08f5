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
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from aircraft.trail_env import OBSERVATION_NAMES
from ccwnet.mediation import DIAGNOSTICS
from ccwnet.train import (
    Dataset,
    Explanation,
    explain,
    final_references,
    held_out_metrics,
    load_model,
)
from pipeline.artifacts import Column, Schema, read_table, require, write_table
from pipeline.backbone import Backbone
from pipeline.cli import parse_stage_args, run_stage
from pipeline.config import HELD_OUT_SEED, Profile, write_config
from pipeline.flights import FLIGHT_COLUMNS, Flight, FlightPool, Sortie
from pipeline.label import label
from pipeline.parallel import imap_jobs
from pipeline.rollout import ACTION_NAMES, episode_frame
from pipeline.train import RUNS_SCHEMA, SPEC, load_split
from pipeline.wrapped import WrappedPolicy

__all__ = ["CLOSED_LOOP_SCHEMA", "FLIGHTS_SCHEMA", "METRICS_SCHEMA", "main"]

_RUN_KEYS = (
    Column("head", "string", "cbm, capsule or attention ('expert' for the frozen expert)"),
    Column("regime", "string", "baseline or causal ('expert' for the frozen expert)"),
    Column("seed", "int64", "run seed (-1 for the frozen expert)"),
)
METRICS_SCHEMA = Schema(
    "eval/metrics",
    (
        *_RUN_KEYS,
        Column("mse", "float64", "test imitation MSE"),
        *(Column(f"acc_{a}_{b}", "float64", f"test accuracy, {a}/{b}") for a, b in SPEC.pairs),
        Column("alignment", "float64", "test mean active cos(Da_j, IE_j)"),
        *(Column(f"cos_{n}", "float64", f"test cos for {n} where active", True) for n in SPEC.names),
        Column("phi_mu", "float64", "test mean interaction share"),
        *(Column(d, "float64", f"overlap diagnostic {d}", True) for d in DIAGNOSTICS),
    ),
    target="evaluate",
)
CLOSED_LOOP_SCHEMA = Schema(
    "eval/closed_loop",
    (
        *_RUN_KEYS,
        Column("flight_seed", "int64", "held-out env seed"),
        *FLIGHT_COLUMNS,
    ),
    target="evaluate",
)
_POSITIONS = [f"{who}_pos_{a}" for who in ("lead", "chase") for a in "ned"]
_PAIRS = [f"{a}_{b}" for a, b in SPEC.pairs]
FLIGHTS_SCHEMA = Schema(
    "eval/flights",
    (
        *_RUN_KEYS,
        Column("flight_seed", "int64", "held-out env seed"),
        Column("step", "int64", "agent step within the flight, from 0"),
        Column("t_s", "float64", "time since reset, s"),
        *(Column(c, "float64", f"{c.split('_')[0]} position, NED ft") for c in _POSITIONS),
        Column("range_ft", "float64", "range chase-lead, ft"),
        Column("aspect_deg", "float64", "aspect off the lead's tail, deg"),
        Column("in_cone", "bool", "inside the extended-trail cone (False = a cone violation)"),
        *(Column(f"a_{n}", "float32", f"action flown by the wrapper, {n}") for n in ACTION_NAMES),
        Column("pursuit_angle_deg", "float64", "pursuit angle (as in labels.parquet)"),
        Column("flight_path_deg", "float64", "chase flight-path angle (as in labels.parquet)"),
        Column("concept_lead", "bool", "geometric label: Lead (True) or Lag"),
        Column("concept_climb", "bool", "geometric label: Climb (True) or Dive"),
        *(Column(f"score_{p}", "float64", f"wrapper's score of {p}: > 0 = first") for p in _PAIRS),
        *(Column(f"len_{n}", "float64", f"|c_{n}|, the concept vector's length") for n in SPEC.names),
        *(Column(f"da_{n}_{a}", "float64", f"local effect Da_{n} on {a}")
          for n in SPEC.names for a in ACTION_NAMES),
        *(Column(f"ie_{n}_{a}", "float64", f"interventional IE_{n} on {a} (0 if {n} inactive)")
          for n in SPEC.names for a in ACTION_NAMES),
        *(Column(f"cos_{n}", "float64", f"cos(Da_{n}, IE_{n}); NaN where {n} is inactive", True)
          for n in SPEC.names),
        Column("phi_mu", "float64", "interaction share of the step"),
    ),
    target="evaluate",
)  # fmt: skip


def closed_loop(
    profile: Profile, data: Path, runs: pd.DataFrame
) -> tuple[pd.DataFrame, dict[tuple[int, int], Flight]]:
    """Every wrapped policy and the expert on the same held-out flights; also the flights of
    the runs to explain, keyed by (row of runs, flight seed)."""
    backbone = Backbone.load(require(data / "expert" / "policy.zip", "expert"))
    pilots: list[tuple[str, str, int, Any]] = [("expert", "expert", -1, backbone)]
    for run in runs.itertuples():
        policy = WrappedPolicy.load(backbone, require(data / run.path / "model.pt", "ccwnet"))
        pilots.append((run.head, run.regime, int(run.seed), policy))
    seeds = [HELD_OUT_SEED + i for i in range(profile.expert.eval_episodes)]
    sorties = [Sortie(seed=s, backbone=p[3]) for p in pilots for s in seeds]
    explained_seeds = set(profile.evaluate.explain_seeds)
    rows, kept = [], {}
    with FlightPool(profile.env, profile.evaluate.workers) as pool:
        flights = tqdm(pool.map(sorties), total=len(sorties), desc="evaluate: flights", unit="flight")
        for i, flight in enumerate(flights):
            pilot = i // len(seeds)
            head, regime, seed, _ = pilots[pilot]
            summary = dict(flight.summary)
            summary["flight_seed"] = summary.pop("seed")
            rows.append({"head": head, "regime": regime, "seed": seed, **summary})
            if pilot > 0 and seed in explained_seeds:
                kept[(pilot - 1, summary["flight_seed"])] = flight
    return pd.DataFrame(rows)[CLOSED_LOOP_SCHEMA.names], kept


def flight_frame(flight: Flight, lead_rule: str) -> pd.DataFrame:
    """A flown flight's steps with their geometric labels, and the observations x_* (which
    flights.parquet leaves out) for the estimates."""
    steps = episode_frame(flight)
    labels = label(steps, lead_rule)
    out = steps[["step", "t_s", *_POSITIONS, "range_ft", "aspect_deg", "in_cone",
                 *(f"a_{n}" for n in ACTION_NAMES),
                 *(f"x_{n}" for n in OBSERVATION_NAMES)]].copy()  # fmt: skip
    out.insert(0, "flight_seed", np.int64(flight.summary["seed"]))
    for col in ("pursuit_angle_deg", "flight_path_deg", "concept_lead", "concept_climb"):
        out[col] = labels[col].to_numpy()
    return out


def explanation_columns(explained: Explanation) -> dict[str, np.ndarray]:
    """An Explanation's per-step columns of flights.parquet."""
    ex = {k: v.numpy() for k, v in explained._asdict().items() if k != "diagnostics"}
    cols = {f"score_{p}": ex["scores"][:, i] for i, p in enumerate(_PAIRS)}
    for j, n in enumerate(SPEC.names):
        cols[f"len_{n}"] = ex["lengths"][:, j]
        for k, a in enumerate(ACTION_NAMES):
            cols[f"da_{n}_{a}"] = ex["effects"][:, j, k]
            cols[f"ie_{n}_{a}"] = ex["ie"][:, j, k]
    for j, n in enumerate(SPEC.names):
        cols[f"cos_{n}"] = np.where(ex["active"][:, j], ex["cos"][:, j], np.nan)
    cols["phi_mu"] = ex["phi_mu"]
    return {k: np.asarray(v, np.float64) for k, v in cols.items()}


_SPLITS: dict[Path, dict] = {}


def _evaluate_run(job: tuple[Path, str, pd.DataFrame | None, np.ndarray | None]) -> tuple[dict, Any]:
    """One run's test metrics, and the explanations of its kept flights (None if none).

    job: data folder, run folder, the kept flights' steps (flight_frame) and their latents.
    """
    torch.set_num_threads(1)
    data, path, frame, z = job
    if data not in _SPLITS:  # one read per worker process
        _SPLITS[data] = load_split(data)
    splits = _SPLITS[data]
    model, cfg = load_model(data / path / "model.pt")
    references = final_references(model, cfg, splits["train"])  # for the test rows and flights
    metrics = held_out_metrics(model, cfg, splits["train"], splits["test"], references)
    if frame is None:
        return metrics, None
    steps = Dataset.from_numpy(z, frame[[f"x_{n}" for n in OBSERVATION_NAMES]].to_numpy(),
                               frame[["concept_lead", "concept_climb"]].to_numpy(),
                               frame[[f"a_{n}" for n in ACTION_NAMES]].to_numpy())  # fmt: skip
    explained = explain(model, steps, cfg, references, torch.Generator().manual_seed(cfg.seed))
    return metrics, frame.assign(**explanation_columns(explained))


def offline(
    profile: Profile, data: Path, runs: pd.DataFrame, kept: dict[tuple[int, int], Flight]
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """One row of test metrics per run, and the per-step explanations of the kept flights."""
    jobs = []
    for i, run in enumerate(runs.itertuples()):
        require(data / run.path / "model.pt", "ccwnet")
        flights = [f for (r, _), f in sorted(kept.items()) if r == i]
        if not flights:
            jobs.append((data, run.path, None, None))
            continue
        frame = pd.concat([flight_frame(f, profile.labels.lead_rule) for f in flights],
                          ignore_index=True)  # fmt: skip
        jobs.append((data, run.path, frame, np.concatenate([f.trace["z"] for f in flights])))
    rows, explained = [], []
    results = imap_jobs(_evaluate_run, jobs, profile.evaluate.workers, "evaluate: runs", "run")
    for run, (metrics, frame) in zip(runs.itertuples(), results, strict=True):
        keys = {"head": run.head, "regime": run.regime, "seed": int(run.seed)}
        rows.append({**keys, **metrics})
        if frame is not None:
            explained.append(frame.assign(**keys))
    flights = pd.concat(explained, ignore_index=True) if explained else FLIGHTS_SCHEMA.empty()
    return pd.DataFrame(rows)[METRICS_SCHEMA.names], flights[FLIGHTS_SCHEMA.names]


def run(profile: Profile, data: Path) -> None:
    runs = read_table(data / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    load_split(data)  # fail early, with a clear error, before any flight
    out = data / "eval"
    loop, kept = closed_loop(profile, data, runs)
    metrics, flights = offline(profile, data, runs, kept)
    write_config(profile, out / "config.json")
    write_table(loop, out / "closed_loop.parquet", CLOSED_LOOP_SCHEMA)
    write_table(flights, out / "flights.parquet", FLIGHTS_SCHEMA)
    write_table(metrics, out / "metrics.parquet", METRICS_SCHEMA)  # the Make target, last
    print(f"evaluate: {len(metrics)} runs, {len(loop)} flights, {len(flights)} explained steps "
          f"-> {out}")  # fmt: skip
    table = loop.groupby(["head", "regime"])["in_cone"].mean().round(3)
    print("closed-loop in-cone fraction (mean over runs and flights):")
    print(table.to_string())


def main(argv: list[str] | None = None) -> None:
    profile, data, _ = parse_stage_args(__doc__.splitlines()[0], argv)
    run_stage("evaluate", lambda: run(profile, data), data)


if __name__ == "__main__":
    main()
