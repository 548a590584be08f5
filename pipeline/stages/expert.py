"""Stage `expert`: train the RL expert that flies extended trail (`make expert`).

1. Warm start from the coach (by default the lookahead planner, aircraft.planner, which knows
   the lead's future; or the reactive teacher): behaviour cloning on coach-flown episodes, then
   DAgger rounds (fly the current policy, mixed per step with the coach; label every visited
   state with the coach's action; refit on everything gathered). The student sees only the
   env's observations: "learning by cheating".
2. Constrained PPO fine-tuning (stable-baselines3, PPO-Lagrangian): the env's reward (in-cone
   bonus, cone-centre shaping, action penalty, a penalty on hard-limit terminations) minus one
   Lagrange multiplier per soft-safety term times its cost, each multiplier updated after every
   rollout from the rollout's mean cost against its limit. The first updates fit only the
   value network, so that the warm-started policy is not torn down by an untrained critic.
3. Model selection on validation seeds among the warm start and PPO checkpoints, and a final
   side-by-side evaluation of planner, teacher and expert on held-out seeds and on the
   hand-written lead plans (aircraft.hand_plans).

Outputs in <data>/expert/ (replaced whole at the end): policy.zip (SB3 PPO), training.parquet,
eval.parquet and config.json (the provenance record).
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from aircraft.trail_env import TrailConfig
from pipeline.config import Profile
from pipeline.flying.backbone import Backbone
from pipeline.flying.flights import FlightPool
from pipeline.flying.held_out import held_out_flights, paper_task
from pipeline.infra.artifacts import atomic_path, read_table, staged_folder, write_table
from pipeline.infra.cli import stage_main
from pipeline.infra.parallel import ignoring_sigint
from pipeline.infra.provenance import status, write_record
from pipeline.learning.imitation import warm_start
from pipeline.learning.log import TrainingLog
from pipeline.learning.ppo import build_model, fine_tune, make_vec_env
from pipeline.reporting.side_by_side import side_by_side
from pipeline.tables.expert import EVAL_SCHEMA, TRAINING_SCHEMA

__all__ = ["main", "train_expert"]


def train_expert(profile: Profile, data: Path) -> pd.DataFrame:
    """Run the whole stage into data/expert/, which it replaces whole when all is done."""
    with staged_folder(data / "expert") as out:
        evaluation, best, log = _train(profile, out)
        write_table(log.frame(), out / "training.parquet", TRAINING_SCHEMA)
        write_table(evaluation, out / "eval.parquet", EVAL_SCHEMA)
        write_record(profile, profile, data, "expert", staged=out)
    _print_summary(evaluation, best, log)
    return evaluation


def training_task(profile: Profile) -> TrailConfig:
    """The task the warm start's episodes fly: the profile's, with the lead plans drawn from
    ExpertConfig.train_plan when it is set."""
    plan = profile.expert.train_plan
    return profile.env if plan is None else replace(profile.env, plan=plan)


def _train(profile: Profile, out: Path) -> tuple[pd.DataFrame, dict[str, Any], TrainingLog]:
    """Warm start, fine-tuning and selection; saves out/policy.zip; the held-out flights."""
    cfg = profile.expert
    log = TrainingLog(start=time.perf_counter(), rows=[])
    with ignoring_sigint():  # the env processes leave Ctrl-C to this one
        vec_env = make_vec_env(profile, cfg.n_envs, cfg.seed)
    try:
        model = build_model(profile, vec_env)
        with FlightPool(training_task(profile), cfg.n_envs, cfg.planner) as pool:
            warm_start(model, pool, profile, log)
        with FlightPool(profile.env, cfg.n_envs, cfg.planner) as pool:
            best = fine_tune(model, pool, profile, log)
            model.policy.load_state_dict(best["state"])
            backbone = Backbone.from_policy(model.policy)
            if profile.env.chase_autothrottle:
                with FlightPool(paper_task(profile.env), cfg.n_envs) as paper_pool:
                    evaluation = held_out_flights(pool, backbone, cfg, paper_pool)
            else:
                evaluation = held_out_flights(pool, backbone, cfg)
    finally:
        with contextlib.suppress(BrokenPipeError, EOFError):  # env processes killed already
            vec_env.close()
    with atomic_path(out / "policy.zip") as tmp:
        model.save(tmp)
    return evaluation, best, log


def _print_summary(evaluation: pd.DataFrame, best: dict[str, Any], log: TrainingLog) -> None:
    print(
        f"expert: kept the checkpoint at PPO step {best['at']} (validation in-cone "
        f"{best['score']:.3f}); stage took {time.perf_counter() - log.start:.0f} s"
    )
    print(side_by_side(evaluation))


def show(profile: Profile, data: Path) -> None:
    """Print what a finished stage measured, from its files alone."""
    out = data / "expert"
    print(status(profile, data, "expert"))
    evaluation = read_table(out / "eval.parquet", EVAL_SCHEMA)
    training = read_table(out / "training.parquet", TRAINING_SCHEMA)
    print(
        f"{out}: trained in {training['seconds'].max():.0f} s over "
        f"{training['timesteps'].max()} env steps"
    )
    print(side_by_side(evaluation))


def main(argv: list[str] | None = None) -> None:
    torch.set_num_threads(1)
    stage_main("expert", __doc__.splitlines()[0], train_expert, show, argv)


if __name__ == "__main__":
    main()
