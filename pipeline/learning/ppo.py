"""PPO(-Lagrangian) fine-tuning of the warm-started expert (stable-baselines3).

The env's reward minus one Lagrange multiplier per soft-safety term times its cost, each
multiplier updated after every rollout from the rollout's mean cost against its limit
(`Multipliers`); the first updates fit only the value network, so that an untrained critic
cannot tear down the warm-started policy (`LagrangianMonitor`). Checkpoints are validated on
flights of their own seeds, and the best one is kept.
"""

from __future__ import annotations

import copy
from functools import partial
from typing import Any

import numpy as np
import torch.nn as nn
from stable_baselines3.common.callbacks import BaseCallback
from tqdm import tqdm

from aircraft.trail_env import SAFETY_NAMES, TIME_LIMIT
from pipeline.config import ExpertConfig, PPOConfig, Profile
from pipeline.flying.backbone import Backbone
from pipeline.flying.flights import FlightPool, Sortie
from pipeline.learning.imitation import actor_parameters
from pipeline.learning.log import TrainingLog

__all__ = [
    "LagrangianMonitor",
    "Multipliers",
    "build_model",
    "fine_tune",
    "make_vec_env",
    "validation_score",
]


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
    from stable_baselines3.common.logger import Logger

    cfg, ppo = profile.expert, profile.expert.ppo
    policy_kwargs = {
        "net_arch": {"pi": [*cfg.hidden, cfg.latent_dim], "vf": list(cfg.value_hidden)},
        "activation_fn": nn.Tanh,
        "log_std_init": ppo.log_std_init,
    }
    model = PPO(
        "MlpPolicy",
        vec_env,
        learning_rate=ppo.learning_rate,
        n_steps=ppo.n_steps,
        batch_size=ppo.batch_size,
        n_epochs=ppo.n_epochs,
        gamma=ppo.gamma,
        gae_lambda=ppo.gae_lambda,
        clip_range=ppo.clip_range,
        ent_coef=ppo.ent_coef,
        vf_coef=ppo.vf_coef,
        max_grad_norm=ppo.max_grad_norm,
        target_kl=ppo.target_kl,
        policy_kwargs=policy_kwargs,
        seed=cfg.seed,
        device="cpu",
        verbose=0,
    )
    # SB3's own logger makes a folder /tmp/SB3-<time> at every learn(): one that writes nowhere.
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def validation_score(pool: FlightPool, backbone: Backbone, cfg: ExpertConfig) -> float:
    sorties = [
        Sortie(seed=cfg.validation_seed + i, backbone=backbone) for i in range(cfg.eval_episodes)
    ]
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


class LagrangianMonitor(BaseCallback):
    """PPO's per-rollout bookkeeping: the training table's rows, the multipliers' dual steps,
    the value-only warm-up updates, and the validation of checkpoints every few updates into
    `best` (score, state dict, PPO step)."""

    def __init__(
        self, pool: FlightPool, profile: Profile, log: TrainingLog, best: dict[str, Any]
    ) -> None:
        super().__init__()
        self.pool, self.cfg, self.ppo = pool, profile.expert, profile.expert.ppo
        self.log, self.best = log, best
        self.base_steps = log.timesteps
        self.every = max(1, (self.ppo.timesteps // (self.ppo.n_steps * self.cfg.n_envs)) // 6)
        self.multipliers = Multipliers(self.ppo, profile.env.w_safety)

    def _on_training_start(self) -> None:
        self.actor = [*actor_parameters(self.model.policy), self.model.policy.log_std]
        self.bar = tqdm(total=self.ppo.timesteps, desc="expert: PPO", unit="step")
        self.update = 0
        self._set_actor_trainable(self.ppo.value_warmup_updates == 0)
        self._push_multipliers()

    def _push_multipliers(self) -> None:
        if self.multipliers.enabled:
            self.training_env.env_method("set_safety_weights", self.multipliers.values)

    def _set_actor_trainable(self, trainable: bool) -> None:
        for p in self.actor:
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
        self.log.timesteps = self.base_steps + self.model.num_timesteps
        mean_costs = self.costs / self.steps
        self.log.add(
            phase="ppo",
            update=self.update,
            in_cone=self.in_cone / self.steps,
            mean_return=np.mean(self.returns) if self.returns else np.nan,
            episode_len=np.mean(self.lengths) if self.lengths else np.nan,
            terminations=self.terms,
            safety_violations=self.unsafe / self.steps,
            **self.multipliers.columns(mean_costs),
        )
        self.multipliers.update(mean_costs)
        self._push_multipliers()
        self.update += 1
        self._set_actor_trainable(self.update > self.ppo.value_warmup_updates)
        self.bar.set_postfix(in_cone=f"{self.in_cone / self.steps:.2f}")
        if self.update > self.ppo.value_warmup_updates and self.update % self.every == 0:
            self._check()

    def _record_losses(self) -> None:
        values = self.model.logger.name_to_value
        self.log.rows[-1].update(
            loss=values.get("train/loss", np.nan),
            value_loss=values.get("train/value_loss", np.nan),
            approx_kl=values.get("train/approx_kl", np.nan),
        )

    def _check(self) -> None:
        score = validation_score(self.pool, Backbone.from_policy(self.model.policy), self.cfg)
        self.log.rows[-1]["validation"] = score
        if score > self.best["score"]:
            self.best.update(
                score=score,
                state=copy.deepcopy(self.model.policy.state_dict()),
                at=self.model.num_timesteps,
            )

    def _on_training_end(self) -> None:
        self._record_losses()
        self._check()
        self.bar.close()


def fine_tune(model, pool: FlightPool, profile: Profile, log: TrainingLog) -> dict[str, Any]:
    """PPO(-Lagrangian) on the warm-started model; the state dict of the best validated
    checkpoint (the warm start itself when no PPO checkpoint beats it)."""
    cfg, ppo = profile.expert, profile.expert.ppo
    best = {
        "score": validation_score(pool, Backbone.from_policy(model.policy), cfg),
        "state": copy.deepcopy(model.policy.state_dict()),
        "at": 0,
    }
    log.rows[-1]["validation"] = best["score"]
    if ppo.timesteps > 0:
        monitor = LagrangianMonitor(pool, profile, log, best)
        model.learn(total_timesteps=ppo.timesteps, callback=monitor, reset_num_timesteps=True)
    return best
