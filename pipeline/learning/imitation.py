"""The expert's warm start: behaviour cloning on coach-flown episodes, then DAgger rounds.

DAgger: fly the current policy, mixed per step with the coach; label every visited state with
the coach's action; refit on everything gathered. The student sees only the env's
observations ("learning by cheating").
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
from tqdm import tqdm

from pipeline.config import ExpertConfig, Profile
from pipeline.flying.backbone import Backbone
from pipeline.flying.flights import FlightPool, Sortie
from pipeline.learning.log import TrainingLog, flight_stats

__all__ = ["actor_parameters", "warm_start"]


def actor_parameters(policy) -> list[nn.Parameter]:
    return [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]


def _action_mean(policy, obs: torch.Tensor) -> torch.Tensor:
    return policy.action_net(policy.mlp_extractor.forward_actor(obs))


def _fit(policy, obs: np.ndarray, target: np.ndarray, cfg: ExpertConfig, seed: int) -> float:
    """Supervised epochs of the actor on (obs, teacher action); the last epoch's mean MSE."""
    params = actor_parameters(policy)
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


def warm_start(model, pool: FlightPool, profile: Profile, log: TrainingLog) -> None:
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
        act_all += [f.trace["coach"] for f in flights]
        log.timesteps += sum(f.summary["steps"] for f in flights)
        loss = _fit(
            model.policy, np.concatenate(obs_all), np.concatenate(act_all), cfg, cfg.seed + k
        )
        log.add(phase=kind or "bc", update=k, loss=loss, **flight_stats(flights))
        bar.set_postfix(in_cone=f"{log.rows[-1]['in_cone']:.2f}", mse=f"{loss:.4f}")
    bar.close()
