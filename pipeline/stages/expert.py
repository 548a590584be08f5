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
import copy
import time
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
import torch.nn as nn
from tqdm import tqdm

from aircraft.hand_plans import HAND_PLANS
from aircraft.trail_env import SAFETY_NAMES, TIME_LIMIT, TrailConfig
from pipeline.artifacts import atomic_path, read_table, staged_folder, write_table
from pipeline.backbone import Backbone
from pipeline.cli import stage_main
from pipeline.config import ExpertConfig, PPOConfig, Profile
from pipeline.flights import GENERATED, Flight, FlightPool, Sortie, summary_frame
from pipeline.parallel import ignoring_sigint
from pipeline.provenance import status, write_record
from pipeline.stats import mean_ci, paired
from pipeline.tables import EVAL_SCHEMA, EXPERT_BASELINES, TRAINING_SCHEMA

__all__ = ["main", "train_expert"]


@dataclass
class _Log:
    """The training table as it grows, with the stage's clock and step count."""

    start: float
    rows: list[dict[str, Any]]
    timesteps: int = 0

    def add(self, **row: Any) -> None:
        base = {c.name: np.nan for c in TRAINING_SCHEMA.columns}
        base.update(timesteps=self.timesteps, seconds=time.perf_counter() - self.start, **row)
        self.rows.append(base)

    def frame(self) -> pd.DataFrame:
        df = pd.DataFrame(self.rows, columns=TRAINING_SCHEMA.names)
        for col in TRAINING_SCHEMA.columns:
            if col.dtype == "int64":
                df[col.name] = df[col.name].astype("int64")
            elif col.dtype == "float64":
                df[col.name] = df[col.name].astype("float64")
        return df


def _flight_stats(flights: list[Flight]) -> dict[str, Any]:
    steps = sum(f.summary["steps"] for f in flights)
    return {
        "in_cone": sum(int(f.trace["in_cone"].sum()) for f in flights) / steps,
        "mean_return": float(np.mean([f.summary["return"] for f in flights])),
        "episode_len": float(np.mean([f.summary["steps"] for f in flights])),
        "terminations": sum(f.summary["termination"] != TIME_LIMIT for f in flights),
        "safety_violations": sum(f.summary["safety_violations"] for f in flights) / steps,
    }


# ---------------------------------------------------------------- the model
def _make_env(config):
    import gymnasium
    from stable_baselines3.common.monitor import Monitor

    import aircraft

    return Monitor(gymnasium.make(aircraft.ENV_ID, config=config))


def make_vec_env(profile: Profile, n_envs: int, seed: int):
    """SB3 vectorised envs (one process each when n_envs > 1) with episode monitors, seeded."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    factories = [partial(_make_env, profile.env)] * n_envs
    vec_env = (
        SubprocVecEnv(factories, start_method="spawn") if n_envs > 1 else DummyVecEnv(factories)
    )
    vec_env.seed(seed)
    return vec_env


def build_model(profile: Profile, vec_env):
    """A PPO whose policy is hidden -> latent (tanh) -> linear action mean; separate critic."""
    from stable_baselines3 import PPO

    cfg, ppo = profile.expert, profile.expert.ppo
    policy_kwargs = {
        "net_arch": {"pi": [*cfg.hidden, cfg.latent_dim], "vf": list(cfg.value_hidden)},
        "activation_fn": nn.Tanh,
        "log_std_init": ppo.log_std_init,
    }
    return PPO(
        "MlpPolicy", vec_env, learning_rate=ppo.learning_rate, n_steps=ppo.n_steps,
        batch_size=ppo.batch_size, n_epochs=ppo.n_epochs, gamma=ppo.gamma,
        gae_lambda=ppo.gae_lambda, clip_range=ppo.clip_range, ent_coef=ppo.ent_coef,
        vf_coef=ppo.vf_coef, max_grad_norm=ppo.max_grad_norm, target_kl=ppo.target_kl,
        policy_kwargs=policy_kwargs, seed=cfg.seed, device="cpu", verbose=0,
    )  # fmt: skip


def _actor_parameters(policy) -> list[nn.Parameter]:
    return [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]


def _action_mean(policy, obs: torch.Tensor) -> torch.Tensor:
    return policy.action_net(policy.mlp_extractor.forward_actor(obs))


# -------------------------------------------------------------- warm start
def _fit(policy, obs: np.ndarray, target: np.ndarray, cfg: ExpertConfig, seed: int) -> float:
    """Supervised epochs of the actor on (obs, teacher action); the last epoch's mean MSE."""
    params = _actor_parameters(policy)
    opt = torch.optim.Adam(params, lr=cfg.bc_learning_rate)
    x, y = torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(target, dtype=torch.float32)
    gen = torch.Generator().manual_seed(seed)
    loss_sum = 0.0
    for _ in range(cfg.bc_epochs):
        perm, loss_sum = torch.randperm(len(x), generator=gen), 0.0
        for i in range(0, len(x), cfg.bc_batch_size):
            idx = perm[i : i + cfg.bc_batch_size]
            loss = ((_action_mean(policy, x[idx]) - y[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            loss_sum += float(loss.detach()) * len(idx)
    return loss_sum / len(x)


def warm_start(model, pool: FlightPool, profile: Profile, log: _Log) -> None:
    """Behaviour cloning on coach flights, then DAgger rounds, all into model.policy."""
    cfg = profile.expert
    rounds = [(None, cfg.bc_episodes)] + [("dagger", cfg.dagger_episodes)] * cfg.dagger_rounds
    obs_all: list[np.ndarray] = []
    act_all: list[np.ndarray] = []
    next_seed = cfg.seed
    bar = tqdm(total=sum(n for _, n in rounds), desc="expert: warm start", unit="episode")
    for k, (kind, episodes) in enumerate(rounds):
        backbone = None if kind is None else Backbone.from_policy(model.policy)
        sorties = [
            Sortie(
                seed=next_seed + i,
                backbone=backbone,
                beta=cfg.dagger_beta * cfg.dagger_beta_decay ** max(k - 1, 0),
                label=True,
                coach=cfg.coach,
            )
            for i in range(episodes)
        ]
        next_seed += episodes
        flights = []
        for flight in pool.map(sorties):
            flights.append(flight)
            bar.update()
        obs_all += [f.trace["obs"] for f in flights]
        act_all += [f.trace["teacher"] for f in flights]
        log.timesteps += sum(f.summary["steps"] for f in flights)
        loss = _fit(
            model.policy, np.concatenate(obs_all), np.concatenate(act_all), cfg, cfg.seed + k
        )
        log.add(phase=kind or "bc", update=k, loss=loss, **_flight_stats(flights))
        bar.set_postfix(in_cone=f"{log.rows[-1]['in_cone']:.2f}", mse=f"{loss:.4f}")
    bar.close()


# ------------------------------------------------------------ fine-tuning
def _validation_score(pool: FlightPool, backbone: Backbone, cfg: ExpertConfig) -> float:
    sorties = [Sortie(seed=cfg.validation_seed + i, backbone=backbone)
               for i in range(cfg.eval_episodes)]  # fmt: skip
    return float(np.mean([f.summary["in_cone"] for f in pool.map(sorties)]))


class Multipliers:
    """PPO-Lagrangian's multipliers, one per soft-safety term (SAFETY_NAMES): after each
    rollout, lambda <- max(0, lambda + lr * (mean cost - limit)). Fixed at the env's w_safety
    when the profile is not lagrangian."""

    def __init__(self, ppo: PPOConfig, w_safety: float) -> None:
        self.enabled = ppo.lagrangian
        self.limits = np.asarray(ppo.cost_limits, np.float64)
        self.lr = ppo.multiplier_lr
        init = ppo.multiplier_init if ppo.lagrangian else w_safety
        self.values = np.full(len(SAFETY_NAMES), float(init))

    def update(self, mean_costs: np.ndarray) -> None:
        """One dual step from a rollout's mean cost per step of each term."""
        if self.enabled:
            self.values = np.maximum(0.0, self.values + self.lr * (mean_costs - self.limits))

    def columns(self, mean_costs: np.ndarray) -> dict[str, float]:
        """The training-table columns of one update: its costs and the multipliers it used."""
        out = {f"cost_{n}": float(c) for n, c in zip(SAFETY_NAMES, mean_costs, strict=True)}
        out |= {f"multiplier_{n}": float(v) for n, v in zip(SAFETY_NAMES, self.values, strict=True)}
        return out


def fine_tune(model, pool: FlightPool, profile: Profile, log: _Log) -> dict[str, Any]:
    """PPO(-Lagrangian) on the warm-started model; the state dict of the best validated
    checkpoint (the warm start itself when no PPO checkpoint beats it)."""
    from stable_baselines3.common.callbacks import BaseCallback

    cfg, ppo = profile.expert, profile.expert.ppo
    best = {"score": _validation_score(pool, Backbone.from_policy(model.policy), cfg),
            "state": copy.deepcopy(model.policy.state_dict()), "at": 0}  # fmt: skip
    log.rows[-1]["validation"] = best["score"]
    base_steps = log.timesteps
    updates_between_checks = max(1, (ppo.timesteps // (ppo.n_steps * cfg.n_envs)) // 6)
    actor = [*_actor_parameters(model.policy), model.policy.log_std]
    multipliers = Multipliers(ppo, profile.env.w_safety)

    class Monitor(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=ppo.timesteps, desc="expert: PPO", unit="step")
            self.update = 0
            self._set_actor_trainable(ppo.value_warmup_updates == 0)
            self._push_multipliers()

        def _push_multipliers(self) -> None:
            if multipliers.enabled:
                self.training_env.env_method("set_safety_weights", multipliers.values)

        def _set_actor_trainable(self, trainable: bool) -> None:
            for p in actor:
                p.requires_grad_(trainable)

        def _on_rollout_start(self) -> None:
            self.steps = self.in_cone = self.unsafe = self.terms = 0
            self.costs = np.zeros(len(SAFETY_NAMES))
            self.returns: list[float] = []
            self.lengths: list[int] = []
            if self.update > 0:
                self._record_losses()

        def _on_step(self) -> bool:
            for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
                self.steps += 1
                self.in_cone += bool(info["in_cone"])
                self.unsafe += bool((info["safety"] > 0.0).any())
                self.costs += np.maximum(info["safety"], 0.0)
                if done:
                    self.returns.append(info["episode"]["r"])
                    self.lengths.append(info["episode"]["l"])
                    self.terms += info.get("termination") != TIME_LIMIT
            self.bar.update(len(self.locals["dones"]))
            return True

        def _on_rollout_end(self) -> None:
            log.timesteps = base_steps + self.model.num_timesteps
            mean_costs = self.costs / self.steps
            log.add(
                phase="ppo", update=self.update, in_cone=self.in_cone / self.steps,
                mean_return=np.mean(self.returns) if self.returns else np.nan,
                episode_len=np.mean(self.lengths) if self.lengths else np.nan,
                terminations=self.terms, safety_violations=self.unsafe / self.steps,
                **multipliers.columns(mean_costs),
            )  # fmt: skip
            multipliers.update(mean_costs)
            self._push_multipliers()
            self.update += 1
            self._set_actor_trainable(self.update > ppo.value_warmup_updates)
            self.bar.set_postfix(in_cone=f"{self.in_cone / self.steps:.2f}")
            if self.update > ppo.value_warmup_updates and self.update % updates_between_checks == 0:
                self._check()

        def _record_losses(self) -> None:
            values = self.model.logger.name_to_value
            log.rows[-1].update(
                loss=values.get("train/loss", np.nan),
                value_loss=values.get("train/value_loss", np.nan),
                approx_kl=values.get("train/approx_kl", np.nan),
            )

        def _check(self) -> None:
            score = _validation_score(pool, Backbone.from_policy(self.model.policy), cfg)
            log.rows[-1]["validation"] = score
            if score > best["score"]:
                best.update(score=score, state=copy.deepcopy(self.model.policy.state_dict()),
                            at=self.model.num_timesteps)  # fmt: skip

        def _on_training_end(self) -> None:
            self._record_losses()
            self._check()
            self.bar.close()

    if ppo.timesteps > 0:
        model.learn(total_timesteps=ppo.timesteps, callback=Monitor(), reset_num_timesteps=True)
    return best


# ------------------------------------------------------------- evaluation
POLICIES = ("planner", "teacher", "paper_teacher", "expert")
"""Who flies the held-out evaluation, in the order the tables list them. `paper_teacher` is
the reactive teacher on the paper's fixed throttle (flown only when the task has the chase
autothrottle): the old baseline, on the same seeds and plans."""


def paper_task(config: TrailConfig) -> TrailConfig:
    """The task with the paper's fixed chase throttle."""
    return replace(config, chase_autothrottle=False)


def held_out_sorties(cfg: ExpertConfig, paper_teacher: bool = False) -> list[tuple[str, Sortie]]:
    """Every held-out flight as (policy, sortie): generated plans on the held-out seeds, then
    each hand-written plan from hand_plan_seeds initial conditions, for every policy
    (`paper_teacher` only when asked: when the task's throttle is not the paper's)."""
    plans = [(GENERATED, cfg.held_out_seed + i) for i in range(cfg.eval_episodes)]
    plans += [(p, cfg.held_out_seed + i) for p in HAND_PLANS for i in range(cfg.hand_plan_seeds)]
    names = [n for n in POLICIES if paper_teacher or n != "paper_teacher"]
    return [(name, Sortie(seed=seed, plan=plan, coach="planner" if name == "planner" else "teacher"))
            for name in names for plan, seed in plans]  # fmt: skip


def held_out_flights(
    pool: FlightPool, backbone: Backbone, cfg: ExpertConfig, paper_pool: FlightPool | None = None
) -> pd.DataFrame:
    """Planner, teacher and expert on the same held-out flights: one row per policy and flight;
    with `paper_pool` (a pool on paper_task) the paper's teacher too."""
    jobs = held_out_sorties(cfg, paper_teacher=paper_pool is not None)
    sorties = [s if name != "expert" else replace(s, backbone=backbone) for name, s in jobs]
    ours = [s for (name, _), s in zip(jobs, sorties, strict=True) if name != "paper_teacher"]
    theirs = [s for (name, _), s in zip(jobs, sorties, strict=True) if name == "paper_teacher"]
    bar = tqdm(total=len(sorties), desc="expert: held-out flights", unit="flight")
    flights: dict[str, list[Flight]] = {"ours": [], "theirs": []}
    for key, flown in (("ours", pool.map(ours)),
                       ("theirs", paper_pool.map(theirs) if theirs else iter(()))):  # fmt: skip
        for flight in flown:
            flights[key].append(flight)
            bar.update()
    bar.close()
    it = {key: iter(f) for key, f in flights.items()}
    ordered = [next(it["theirs" if name == "paper_teacher" else "ours"]) for name, _ in jobs]
    df = summary_frame(ordered).drop(columns="episode")
    return df.assign(policy=[name for name, _ in jobs])[EVAL_SCHEMA.names]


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


def _train(profile: Profile, out: Path) -> tuple[pd.DataFrame, dict[str, Any], _Log]:
    """Warm start, fine-tuning and selection; saves out/policy.zip; the held-out flights."""
    cfg = profile.expert
    log = _Log(start=time.perf_counter(), rows=[])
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


def _print_summary(evaluation: pd.DataFrame, best: dict[str, Any], log: _Log) -> None:
    print(f"expert: kept the checkpoint at PPO step {best['at']} (validation in-cone "
          f"{best['score']:.3f}); stage took {time.perf_counter() - log.start:.0f} s")  # fmt: skip
    print(side_by_side(evaluation))


def side_by_side(evaluation: pd.DataFrame) -> str:
    """Planner, teachers and expert per held-out flight, their means with 95% intervals, and
    the expert's paired difference to each teacher, as text."""
    present = [p for p in POLICIES if p in set(evaluation["policy"])]
    table = evaluation.pivot(index=["plan", "seed"], columns="policy", values="in_cone")[present]
    order = {plan: i for i, plan in enumerate((GENERATED, *HAND_PLANS))}
    table = table.sort_index(key=lambda idx: idx.map(order) if idx.name == "plan" else idx)
    ends = evaluation.pivot(index=["plan", "seed"], columns="policy", values="termination")
    lines = ["  plan                            seed  " + "  ".join(f"{p:>7}" for p in present)]
    for (plan, seed), row in table.iterrows():
        early = [f"{p}: {ends.loc[(plan, seed), p]}" for p in present
                 if ends.loc[(plan, seed), p] != TIME_LIMIT]  # fmt: skip
        note = f"  ({', '.join(early)})" if early else ""
        lines.append(
            f"  {plan:<30}  {seed}  " + "  ".join(f"{row[p]:7.3f}" for p in present) + note
        )
    for group, keep in (("held-out seeds", table.index.get_level_values("plan") == GENERATED),
                        ("hand-written plans", table.index.get_level_values("plan") != GENERATED)):  # fmt: skip
        part = table[keep]
        if part.empty:
            continue
        lines.append(f"{group}, in-cone fraction over {len(part)} flights:")
        for name in present:
            est, early = mean_ci(part[name]), int((ends[keep][name] != TIME_LIMIT).sum())
            lines.append(f"  {name:>7}: mean {est.mean:.3f} [95% CI {est.low:.3f}, {est.high:.3f}], "
                         f"min {part[name].min():.3f}, early ends {early}")  # fmt: skip
        for base in (b for b in EXPERT_BASELINES if {"expert", b} <= set(present)):
            d = paired(part["expert"], part[base])
            test = f"paired t-test p = {d.p:.2g}" if d.tested else "too few pairs for a test"
            lines.append(f"  expert - {base}: {d.mean:+.3f} [95% CI {d.low:+.3f}, {d.high:+.3f}], "
                         f"{test}")  # fmt: skip
    planner = evaluation[evaluation["policy"] == "planner"]
    if len(planner):
        lines.append(f"planner fallbacks to the teacher: {int(planner['fallbacks'].sum())} "
                     f"decisions in {len(planner)} flights")  # fmt: skip
    return "\n".join(lines)


def show(profile: Profile, data: Path) -> None:
    """Print what a finished stage measured, from its files alone."""
    out = data / "expert"
    print(status(profile, data, "expert"))
    evaluation = read_table(out / "eval.parquet", EVAL_SCHEMA)
    training = read_table(out / "training.parquet", TRAINING_SCHEMA)
    print(f"{out}: trained in {training['seconds'].max():.0f} s over "
          f"{training['timesteps'].max()} env steps")  # fmt: skip
    print(side_by_side(evaluation))


def main(argv: list[str] | None = None) -> None:
    torch.set_num_threads(1)
    stage_main("expert", __doc__.splitlines()[0], train_expert, show, argv)


if __name__ == "__main__":
    main()
