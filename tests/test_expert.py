"""The expert stage's parts that need no flight: PPO-Lagrangian's multipliers, its settings."""

import numpy as np
import pytest

from aircraft.trail_env import SAFETY_NAMES
from pipeline.config import ExpertConfig, PPOConfig
from pipeline.stages.expert import Multipliers


def test_multipliers_rise_over_their_limit_and_fall_to_zero_under_it():
    ppo = PPOConfig(cost_limits=(0.1, 0.1, 0.0, 0.0), multiplier_lr=2.0, multiplier_init=1.0)
    lam = Multipliers(ppo, w_safety=1.0)
    lam.update(np.array([0.6, 0.0, 0.0, 0.25]))
    np.testing.assert_allclose(lam.values, [1.0 + 2 * 0.5, 1.0 - 2 * 0.1, 1.0, 1.0 + 2 * 0.25])
    for _ in range(20):
        lam.update(np.zeros(4))
    np.testing.assert_allclose(lam.values, [0.0, 0.0, 1.0, 1.5])  # clamped at zero, at limit 0 held
    row = lam.columns(np.array([0.5, 0.0, 0.0, 0.0]))
    assert row == {**{f"cost_{n}": c for n, c in zip(SAFETY_NAMES, (0.5, 0, 0, 0), strict=True)},
                   **{f"multiplier_{n}": v for n, v in zip(SAFETY_NAMES, lam.values, strict=True)}}  # fmt: skip


def test_fixed_penalties_when_not_lagrangian():
    lam = Multipliers(PPOConfig(lagrangian=False), w_safety=2.5)
    lam.update(np.full(4, 10.0))
    np.testing.assert_array_equal(lam.values, np.full(4, 2.5))


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: PPOConfig(cost_limits=(0.0, 0.0)), "cost_limits"),
        (lambda: PPOConfig(cost_limits=(-1.0, 0.0, 0.0, 0.0)), "cost_limits"),
        (lambda: PPOConfig(multiplier_lr=-1.0), "multiplier_lr"),
        (lambda: ExpertConfig(coach="oracle"), "coach"),
        (lambda: ExpertConfig(hand_plan_seeds=-1), "hand_plan_seeds"),
        (lambda: ExpertConfig(dagger_beta_decay=1.5), "dagger_beta_decay"),
    ],
)
def test_bad_expert_settings_name_their_field(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_the_warm_start_flies_the_training_plans_and_nothing_else_changes():
    from dataclasses import replace

    from aircraft.lead import PlanConfig
    from pipeline.config import get_profile
    from pipeline.stages.expert import training_task

    profile = get_profile("smoke")
    own = replace(profile, expert=replace(profile.expert, train_plan=None))
    assert training_task(own) == profile.env
    wide = PlanConfig(bank_deg=(20.0, 75.0))
    task = training_task(replace(profile, expert=replace(profile.expert, train_plan=wide)))
    assert task.plan == wide and replace(task, plan=profile.env.plan) == profile.env


def test_the_multipliers_reach_the_env_processes_reward():
    """The callback pushes multipliers with env_method through SB3's wrappers: they must land."""
    from pipeline.config import get_profile
    from pipeline.stages.expert import make_vec_env

    vec_env = make_vec_env(get_profile("smoke"), 1, seed=0)
    try:
        vec_env.env_method("set_safety_weights", np.array([0.5, 2.0, 0.0, 3.0]))
        (weights,) = vec_env.get_attr("safety_weights")
        np.testing.assert_array_equal(weights, [0.5, 2.0, 0.0, 3.0])
    finally:
        vec_env.close()
