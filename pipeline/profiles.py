"""The named profiles (smoke, default, paper), each built and checked when first asked for,
and the profile a command names: a named one with its key=value overrides applied."""

from __future__ import annotations

import dataclasses
import functools
import os
import typing
from collections.abc import Mapping

from aircraft.planner import PlannerConfig
from aircraft.trail_env import TrailConfig
from ccwnet import TrainConfig
from pipeline.config import (
    CCWNetConfig,
    EvaluateConfig,
    ExpertConfig,
    LabelConfig,
    PPOConfig,
    Profile,
    RolloutConfig,
)
from pipeline.overrides import OVERRIDES_ENV, folder_name, override, override_items

__all__ = ["PROFILES", "get_profile", "profile_from", "resolve_profile"]


def _smoke() -> Profile:
    return Profile(
        name="smoke",
        env=TrailConfig(episode_s=20.0),
        expert=ExpertConfig(
            n_envs=2,
            hidden=(32,),
            latent_dim=16,
            value_hidden=(32,),
            bc_episodes=2,
            dagger_rounds=1,
            dagger_episodes=2,
            bc_epochs=3,
            eval_episodes=2,
            planner=PlannerConfig(horizon_s=3.0, samples=32),
            hand_plan_seeds=1,
            ppo=PPOConfig(
                timesteps=1_024, n_steps=256, batch_size=128, n_epochs=2, value_warmup_updates=1
            ),
        ),
        rollouts=RolloutConfig(samples=1_000, episodes_per_batch=2),
        # The smoke rollouts climb for a few dozen steps only: a narrow deadband keeps every
        # treatment group in both folds while still leaving some steps unlabelled.
        labels=LabelConfig(climb_deadband_deg=0.05),
        evaluate=EvaluateConfig(
            interventions=8, intervention_window_s=2.0, counterfactual_steps=300
        ),
        ccwnet=CCWNetConfig(
            seeds=(0,),
            train=TrainConfig(
                concept_dim=4,
                hidden=(16,),
                epochs=3,
                warmup_epochs=1,
                batch_size=128,
                samples=32,
                grad_clip=5.0,
                keep="best",
            ),
        ),
    )


def _default() -> Profile:
    return Profile(name="default")


def _paper() -> Profile:
    # The paper profile flies the default expert: appendix D's 1M PPO steps after 12 DAgger
    # rounds add ~25 minutes and nothing measurable (PPO's validation score peaks by step
    # 65,536 and only holds or falls after it; see docs/results.md, "The expert").
    return Profile(
        name="paper",
        rollouts=RolloutConfig(samples=500_000),
        ccwnet=CCWNetConfig(
            seeds=(0, 1, 2, 3, 4),
            head_costs=(("cbm", 1.0), ("capsule", 1.8), ("attention", 1.4)),
            # Per-epoch validation alignment on 20k of the ~76k validation rows (MSE and accuracy on
            # all): the estimate's cost scales with the rows, its standard error is ~0.002 at 20k.
            # Compiled steps: 100 epochs of 1,364 steps repay the minutes of compiling many times.
            # The reference model moves half way to its run each epoch, not a tenth: at p = 0.1
            # the attention runs were still catching up with their targets at epoch 100 (see
            # docs/definitions.md, "Reference model").
            train=TrainConfig(
                epochs=100,
                warmup_epochs=50,
                batch_size=256,
                learning_rate=1e-4,
                samples=32,
                grad_clip=5.0,
                keep="best",
                val_rows=20_000,
                compile=True,
                baseline_alignment_every=5,
                refresh_fraction=0.5,
            ),
        ),
    )


_BUILDERS: dict[str, typing.Callable[[], Profile]] = {
    "smoke": _smoke,
    "default": _default,
    "paper": _paper,
}


@functools.cache
def _built(name: str) -> Profile:
    try:
        return _BUILDERS[name]()
    except (ValueError, TypeError) as err:  # TypeError: a lower package's check met a wrong type
        raise ValueError(f"profile {name!r} (pipeline/profiles.py): {err}") from None


class _Profiles(Mapping[str, Profile]):
    """The named profiles, each built and checked when first asked for: a bad value in this
    file is then get_profile's one-line ValueError, not a traceback at import."""

    def __getitem__(self, name: str) -> Profile:
        if name not in _BUILDERS:
            raise KeyError(name)
        return _built(name)

    def __iter__(self) -> typing.Iterator[str]:
        return iter(_BUILDERS)

    def __len__(self) -> int:
        return len(_BUILDERS)


PROFILES: Mapping[str, Profile] = _Profiles()


def get_profile(name: str) -> Profile:
    """The named profile; a ValueError lists the known names."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    return PROFILES[name]


def resolve_profile(name: str, overrides: tuple[str, ...] | list[str] = ()) -> Profile:
    """The named profile with key=value overrides applied and named for its own data folder
    (ValueError, one line, for an unknown profile, key or value)."""
    base = get_profile(name)
    items = tuple(dict.fromkeys(i.strip() for i in overrides if i.strip()))
    if not items:
        return base
    changed = override(base, items)
    return dataclasses.replace(changed, name=folder_name(base.name, items), overrides=items)


def profile_from(name: str, sets: list[str] | None = None) -> Profile:
    """The profile a command names: `name` with the `--set` items given, else with those Make
    hands over in OVERRIDES_ENV (ValueError, one line, when any is wrong)."""
    texts = sets if sets else [os.environ.get(OVERRIDES_ENV, "")]
    return resolve_profile(name, [i for t in texts for i in override_items(t)])
