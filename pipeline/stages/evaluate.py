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

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from aircraft.trail_env import ACTION_NAMES
from ccwnet import (
    CCWNet,
    Dataset,
    Explanation,
    TrainConfig,
    explain,
    final_references,
    held_out_metrics,
    load_model,
    read_identity,
)
from pipeline.artifacts import (
    ArtifactError,
    read_table,
    reading,
    require,
    staged_folder,
    write_table,
)
from pipeline.backbone import Backbone
from pipeline.cli import stage_main
from pipeline.concepts import SPEC, TREATMENT_COLUMNS, label
from pipeline.config import Profile, read_profile
from pipeline.flights import GENERATED, Flight, FlightPool, Pilot, Sortie
from pipeline.parallel import imap_jobs
from pipeline.provenance import read_record, status, write_record
from pipeline.splits import X_COLUMNS, load_split
from pipeline.tables import (
    CLOSED_LOOP_SCHEMA,
    EVAL_SCHEMA,
    EXPERT_RUN,
    FLIGHTS_SCHEMA,
    METRICS_SCHEMA,
    POSITION_COLUMNS,
    RUNS_SCHEMA,
    RunKey,
    episode_frame,
    latent_width,
)
from pipeline.wrapped import WrappedPolicy

__all__ = ["main"]

Kept = dict[tuple[RunKey, int], Flight]
"""The flights to explain, by (run, flight seed)."""


def load_run(data: Path, key: RunKey, path: str, backbone: Backbone) -> tuple[CCWNet, TrainConfig]:
    """The run's model, checked to be that run's (its identity against runs.parquet and the
    rollouts the stage was given) and to read the expert's latent; ArtifactError otherwise."""
    file = data / path / "model.pt"
    with reading(file, "ccwnet", "model file"):
        try:
            identity = read_identity(file)
            model, cfg = load_model(file)
        except ValueError as err:
            raise ArtifactError(file, str(err).removeprefix(f"{file}: "), "ccwnet") from None
    said = {k: identity.get(k) for k in ("head", "regime", "seed")}
    if said != key._asdict():
        raise ArtifactError(file, f"is the model of run {identity.get('run', '?')}, "
                                  f"not {key.name} as runs.parquet says", "ccwnet")  # fmt: skip
    rollouts = read_record(data, "rollouts")["outputs"]["rollouts.parquet"]
    if identity.get("rollouts") != rollouts:
        raise ArtifactError(file, "was trained on other rollouts than rollouts.parquet", "ccwnet")
    if model.latent_dim != backbone.latent_dim:
        raise ArtifactError(file, f"reads a latent of width {model.latent_dim}, the expert's is "
                                  f"{backbone.latent_dim}", "ccwnet")  # fmt: skip
    return model, cfg


def run_keys(runs: pd.DataFrame) -> list[RunKey]:
    """The runs of runs.parquet, in its order."""
    return [RunKey(r.head, r.regime, int(r.seed)) for r in runs.itertuples()]


def closed_loop(
    profile: Profile, data: Path, runs: pd.DataFrame, seeds: list[int]
) -> tuple[pd.DataFrame, Kept]:
    """Every wrapped policy and the expert on the same held-out flights, in profile.env; also
    the flights of the runs to explain (seeds in profile.evaluate.explain_seeds)."""
    backbone = Backbone.load(data / "expert" / "policy.zip", profile.expert)
    width = latent_width(data / "rollouts.parquet")
    if width != backbone.latent_dim:
        raise ArtifactError(data / "rollouts.parquet", f"holds latents of width {width}, the "
                            f"expert's are {backbone.latent_dim}", "rollouts")  # fmt: skip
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


def flight_frame(flight: Flight, lead_rule: str) -> pd.DataFrame:
    """A flown flight's steps with their geometric labels, and the observations x_* (which
    flights.parquet leaves out) for the estimates."""
    steps = episode_frame(flight)
    labels = label(steps, lead_rule)
    out = steps[["step", "t_s", *POSITION_COLUMNS, "range_ft", "aspect_deg", "in_cone",
                 *(f"a_{n}" for n in ACTION_NAMES), *X_COLUMNS]].copy()  # fmt: skip
    out.insert(0, "flight_seed", np.int64(flight.summary["seed"]))
    for col in ("pursuit_angle_deg", "flight_path_deg", *TREATMENT_COLUMNS):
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


def _evaluate_run(
    splits: dict[str, Dataset], job: tuple[Path, pd.DataFrame | None, np.ndarray | None]
) -> tuple[dict, pd.DataFrame | None]:
    """One run's test metrics, and the explanations of its kept flights (None if none).

    job: the run's model file, the kept flights' steps (flight_frame) and their latents.
    """
    torch.set_num_threads(1)
    path, frame, z = job
    model, cfg = load_model(path)
    references = final_references(model, cfg, splits["train"])  # for the test rows and flights
    metrics = held_out_metrics(model, cfg, splits["train"], splits["test"], references)
    if frame is None:
        return metrics, None
    steps = Dataset.from_numpy(z, frame[list(X_COLUMNS)].to_numpy(),
                               frame[list(TREATMENT_COLUMNS)].to_numpy(),
                               frame[[f"a_{n}" for n in ACTION_NAMES]].to_numpy())  # fmt: skip
    explained = explain(model, steps, cfg, references, torch.Generator().manual_seed(cfg.seed))
    return metrics, frame.assign(**explanation_columns(explained))


def offline(
    data: Path, runs: pd.DataFrame, kept: Kept, seeds: list[int], profile: Profile
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """One row of test metrics per run, and the per-step explanations of the kept flights."""
    keys, jobs = run_keys(runs), []
    for key, path in zip(keys, runs["path"], strict=True):
        model = require(data / path / "model.pt", "ccwnet")
        flights = [kept[(key, seed)] for seed in seeds if (key, seed) in kept]
        if not flights:
            jobs.append((model, None, None))
            continue
        frame = pd.concat([flight_frame(f, profile.labels.lead_rule) for f in flights],
                          ignore_index=True)  # fmt: skip
        jobs.append((model, frame, np.concatenate([f.trace["z"] for f in flights])))
    rows, explained = [], []
    results = imap_jobs(_evaluate_run, jobs, profile.evaluate.workers, "evaluate: runs", "run",
                        make_state=load_split, args=(data,))  # fmt: skip
    for key, (metrics, frame) in zip(keys, results, strict=True):
        rows.append({**key._asdict(), **metrics})
        if frame is not None:
            explained.append(frame.assign(**key._asdict()))
    flights = pd.concat(explained, ignore_index=True) if explained else FLIGHTS_SCHEMA.empty()
    return pd.DataFrame(rows)[METRICS_SCHEMA.names], flights[FLIGHTS_SCHEMA.names]


def resolve(profile: Profile, data: Path) -> tuple[Profile, list[int]]:
    """The profile as the earlier stages ran it (their task, seeds and lead rule; this stage's
    own settings), and the held-out flight seeds the expert stage flew."""
    trained = read_profile(data / "expert" / "config.json", "expert")
    labelled = read_profile(data / "labels.json", "labels")
    held_out = read_table(data / "expert" / "eval.parquet", EVAL_SCHEMA)
    mine = (held_out["policy"] == "expert") & (held_out["plan"] == GENERATED)
    seeds = sorted(int(s) for s in held_out.loc[mine, "seed"])
    resolved = replace(profile, env=trained.env, expert=trained.expert, labels=labelled.labels)
    return resolved, seeds


def run(profile: Profile, data: Path) -> None:
    runs = read_table(data / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    load_split(data)  # fail early, with a clear error, before any flight
    resolved, seeds = resolve(profile, data)
    loop, kept = closed_loop(resolved, data, runs, seeds)
    metrics, flights = offline(data, runs, kept, seeds, resolved)
    with staged_folder(data / "eval") as out:
        write_table(loop, out / "closed_loop.parquet", CLOSED_LOOP_SCHEMA)
        write_table(flights, out / "flights.parquet", FLIGHTS_SCHEMA)
        write_table(metrics, out / "metrics.parquet", METRICS_SCHEMA)
        write_record(profile, resolved, data, "evaluate", staged=out)
    print(f"evaluate: {len(metrics)} runs, {len(loop)} flights, {len(flights)} explained steps "
          f"-> {data / 'eval'}")  # fmt: skip
    print(in_cone_table(loop))


def in_cone_table(loop: pd.DataFrame) -> str:
    table = loop.groupby(["head", "regime"])["in_cone"].mean().round(3)
    return "closed-loop in-cone fraction (mean over runs and flights):\n" + table.to_string()


def show(profile: Profile, data: Path) -> None:
    """Print how the finished stage's outputs were made and their closed-loop figures."""
    print(status(profile, data, "evaluate"))
    print(in_cone_table(read_table(data / "eval" / "closed_loop.parquet", CLOSED_LOOP_SCHEMA)))


def main(argv: list[str] | None = None) -> None:
    stage_main("evaluate", __doc__.splitlines()[0], run, show, argv)


if __name__ == "__main__":
    main()
