"""The expert stage's parts that need no flight: PPO-Lagrangian's multipliers, its settings."""

import numpy as np
import pytest

from aircraft.trail_env import SAFETY_NAMES
from pipeline.config import ExpertConfig, PPOConfig
from pipeline.learning.ppo import Multipliers


def test_multipliers_rise_over_their_limit_and_fall_to_zero_under_it():
    ppo = PPOConfig(cost_limits=(0.1, 0.1, 0.0, 0.0), multiplier_lr=2.0, multiplier_init=1.0)
    lam = Multipliers(ppo, w_safety=1.0)
    lam.update(np.array([0.6, 0.0, 0.0, 0.25]))
    np.testing.assert_allclose(lam.values, [1.0 + 2 * 0.5, 1.0 - 2 * 0.1, 1.0, 1.0 + 2 * 0.25])
    for _ in range(20):
        lam.update(np.zeros(4))
    np.testing.assert_allclose(lam.values, [0.0, 0.0, 1.0, 1.5])  # clamped at zero, at limit 0 held
    row = lam.columns(np.array([0.5, 0.0, 0.0, 0.0]))
    assert row == {
        **{f"cost_{n}": c for n, c in zip(SAFETY_NAMES, (0.5, 0, 0, 0), strict=True)},
        **{f"multiplier_{n}": v for n, v in zip(SAFETY_NAMES, lam.values, strict=True)},
    }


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
    from pipeline.profiles import get_profile
    from pipeline.stages.expert import training_task

    profile = get_profile("smoke")
    own = replace(profile, expert=replace(profile.expert, train_plan=None))
    assert training_task(own) == profile.env
    wide = PlanConfig(bank_deg=(20.0, 75.0))
    task = training_task(replace(profile, expert=replace(profile.expert, train_plan=wide)))
    assert task.plan == wide and replace(task, plan=profile.env.plan) == profile.env


def test_the_multipliers_reach_the_env_processes_reward():
    """The callback pushes multipliers with env_method through SB3's wrappers: they must land."""
    from pipeline.learning.ppo import make_vec_env
    from pipeline.profiles import get_profile

    vec_env = make_vec_env(get_profile("smoke"), 1, seed=0)
    try:
        vec_env.env_method("set_safety_weights", np.array([0.5, 2.0, 0.0, 3.0]))
        (weights,) = vec_env.get_attr("safety_weights")
        np.testing.assert_array_equal(weights, [0.5, 2.0, 0.0, 3.0])
    finally:
        vec_env.close()


class _RecordingPool:
    """A FlightPool stand-in that records the sorties and returns tiny labelled flights."""

    def __init__(self, obs_dim: int) -> None:
        self.sorties, self.obs_dim = [], obs_dim

    def map(self, sorties):
        from pipeline.flying.flights import Flight

        for s in sorties:
            self.sorties.append(s)
            trace = {
                "obs": np.zeros((4, self.obs_dim), np.float32),
                "coach": np.zeros((4, 2), np.float32),
                "in_cone": np.ones(4, bool),
            }
            summary = {
                "steps": 4,
                "return": 0.0,
                "termination": "time_limit",
                "safety_violations": 0,
            }
            yield Flight(summary, trace)


def test_dagger_rounds_hand_over_to_the_student_by_beta_decay():
    """Round i of DAgger lets the coach fly with probability dagger_beta * decay^(i-1)."""
    import time
    from dataclasses import replace

    from pipeline.learning.imitation import warm_start
    from pipeline.learning.log import TrainingLog
    from pipeline.learning.ppo import build_model, make_vec_env
    from pipeline.profiles import get_profile

    smoke = get_profile("smoke")
    cfg = replace(
        smoke.expert,
        bc_episodes=1,
        dagger_rounds=3,
        dagger_episodes=2,
        dagger_beta=0.4,
        dagger_beta_decay=0.5,
        bc_epochs=1,
    )
    profile = replace(smoke, expert=cfg)
    vec_env = make_vec_env(profile, 1, seed=0)
    try:
        model = build_model(profile, vec_env)
        pool = _RecordingPool(vec_env.observation_space.shape[0])
        warm_start(model, pool, profile, TrainingLog(start=time.perf_counter(), rows=[]))
    finally:
        vec_env.close()
    betas = [s.beta for s in pool.sorties]
    assert betas == pytest.approx([0.4, 0.4, 0.4, 0.2, 0.2, 0.1, 0.1])
    assert pool.sorties[0].backbone is None and all(s.backbone for s in pool.sorties[1:])


def test_ppo_learns_without_leaving_a_logger_folder_in_the_temp_dir(tmp_path, monkeypatch):
    import tempfile

    from pipeline.learning.ppo import build_model, make_vec_env
    from pipeline.profiles import get_profile

    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr(tempfile, "tempdir", None)  # re-read TMPDIR
    smoke = get_profile("smoke")
    vec_env = make_vec_env(smoke, 1, seed=0)
    try:
        model = build_model(smoke, vec_env)
        model.learn(total_timesteps=smoke.expert.ppo.n_steps)
    finally:
        vec_env.close()
    assert not list(tmp_path.glob("SB3-*")), "SB3's logger made a folder"
