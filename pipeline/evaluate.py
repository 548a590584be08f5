"""Stage `evaluate`: offline test metrics and closed-loop cone checks of every run (`make evaluate`).

Offline, per run on the test split: imitation MSE, concept accuracies, mean active causal
alignment (IE_j matched against the training rows under the run's final model), per-concept
cosines, phi_mu and the overlap diagnostics -> eval/metrics.parquet.

Closed loop: every wrapped policy (frozen backbone latent -> CCW-Net) and the frozen expert
itself fly the same held-out seeds (the expert stage's evaluation flights), full flights ->
eval/closed_loop.parquet, one row per policy and flight.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from tqdm import tqdm

from ccwnet.train import held_out_metrics, load_model
from pipeline.artifacts import Column, Schema, read_table, require, write_table
from pipeline.backbone import Backbone
from pipeline.cli import parse_stage_args, run_stage
from pipeline.config import HELD_OUT_SEED, Profile, write_config
from pipeline.flights import FLIGHT_COLUMNS, FlightPool, Sortie
from pipeline.train import RUNS_SCHEMA, SPEC, load_split
from pipeline.wrapped import WrappedPolicy

__all__ = ["CLOSED_LOOP_SCHEMA", "METRICS_SCHEMA", "main"]

_DIAG = ("coverage", "accepts_per_sample", "ess", "fallback_rate", "dist_min", "dist_median",
         "dist_p90")  # fmt: skip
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
        *(Column(d, "float64", f"overlap diagnostic {d}", True) for d in _DIAG),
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


def offline(data: Path, runs: pd.DataFrame) -> pd.DataFrame:
    """One row of test metrics per run."""
    splits = load_split(data)
    rows = []
    for run in tqdm(list(runs.itertuples()), desc="evaluate: offline", unit="run"):
        model, cfg = load_model(require(data / run.path / "model.pt", "ccwnet"))
        metrics = held_out_metrics(model, cfg, splits["train"], splits["test"])
        rows.append({"head": run.head, "regime": run.regime, "seed": run.seed, **metrics})
    return pd.DataFrame(rows)[METRICS_SCHEMA.names]


def closed_loop(profile: Profile, data: Path, runs: pd.DataFrame) -> pd.DataFrame:
    """Every wrapped policy and the expert on the same held-out flights."""
    backbone = Backbone.load(require(data / "expert" / "policy.zip", "expert"))
    pilots = [("expert", "expert", -1, backbone)]
    for run in runs.itertuples():
        policy = WrappedPolicy.load(backbone, require(data / run.path / "model.pt", "ccwnet"))
        pilots.append((run.head, run.regime, int(run.seed), policy))
    seeds = [HELD_OUT_SEED + i for i in range(profile.expert.eval_episodes)]
    sorties = [Sortie(seed=s, backbone=p[3]) for p in pilots for s in seeds]
    rows = []
    with FlightPool(profile.env, profile.rollouts.n_workers) as pool:
        flights = pool.map(sorties)
        for i, flight in enumerate(tqdm(flights, total=len(sorties), desc="evaluate: flights")):
            head, regime, seed, _ = pilots[i // len(seeds)]
            summary = dict(flight.summary)
            summary["flight_seed"] = summary.pop("seed")
            rows.append({"head": head, "regime": regime, "seed": seed, **summary})
    return pd.DataFrame(rows)[CLOSED_LOOP_SCHEMA.names]


def run(profile: Profile, data: Path) -> None:
    runs = read_table(data / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    out = data / "eval"
    write_config(profile, out / "config.json")
    metrics = offline(data, runs)
    loop = closed_loop(profile, data, runs)
    write_table(loop, out / "closed_loop.parquet", CLOSED_LOOP_SCHEMA)
    write_table(metrics, out / "metrics.parquet", METRICS_SCHEMA)  # the Make target, last
    print(f"evaluate: {len(metrics)} runs, {len(loop)} flights -> {out}")
    table = loop.groupby(["head", "regime"])["in_cone"].mean().round(3)
    print("closed-loop in-cone fraction (mean over runs and flights):")
    print(table.to_string())


def main(argv: list[str] | None = None) -> None:
    profile, data, _ = parse_stage_args(__doc__.splitlines()[0], argv)
    run_stage("evaluate", lambda: run(profile, data))


if __name__ == "__main__":
    main()
