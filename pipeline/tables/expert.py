"""Stage `expert`'s tables: its training log and the held-out flights (data/README.md)."""

from __future__ import annotations

from aircraft.hand_plans import GENERATED, HAND_PLANS
from aircraft.trail_env import SAFETY_NAMES
from pipeline.infra.artifacts import Column, Schema
from pipeline.tables.shared import FLIGHT_COLUMNS

__all__ = ["EVAL_SCHEMA", "EXPERT_BASELINES", "TRAINING_SCHEMA"]

TRAINING_SCHEMA = Schema(
    "expert/training",
    (
        Column(
            "phase",
            "string",
            "bc (coach-flown data), dagger (round k) or ppo",
            values=("bc", "dagger", "ppo"),
        ),
        Column("update", "int64", "round or PPO update index within the phase"),
        Column("timesteps", "int64", "env steps spent so far in the stage"),
        Column("in_cone", "float64", "in-cone fraction of the steps flown in this update"),
        Column("mean_return", "float64", "mean return of the episodes that ended", True),
        Column("episode_len", "float64", "mean length of the episodes that ended, steps", True),
        Column("terminations", "int64", "episodes ended by a hard limit (not the time limit)"),
        Column("safety_violations", "float64", "fraction of steps with a soft-limit violation"),
        Column("loss", "float64", "BC: imitation MSE; PPO: total loss of the update", True),
        Column("value_loss", "float64", "PPO value loss", True),
        Column("approx_kl", "float64", "PPO approximate KL of the update", True),
        *(
            Column(
                f"cost_{n}",
                "float64",
                f"PPO: mean {n} constraint cost per step of the "
                "rollout (the soft limit's positive part)",
                True,
            )
            for n in SAFETY_NAMES
        ),
        *(
            Column(
                f"multiplier_{n}",
                "float64",
                f"PPO: the {n} penalty weight the rollout was "
                "flown with (the Lagrange multiplier when lagrangian)",
                True,
            )
            for n in SAFETY_NAMES
        ),
        Column(
            "validation",
            "float64",
            "in-cone fraction on the validation seeds, where the "
            "checkpoint was validated (after the warm start, then every few PPO updates)",
            True,
        ),
        Column("seconds", "float64", "wall-clock seconds since the stage started"),
    ),
    target="expert",
)
EXPERT_BASELINES = ("teacher", "paper_teacher")
"""The policies of expert/eval.parquet the expert is compared with, flight by flight (paired)."""
EVAL_SCHEMA = Schema(
    "expert/eval",
    (
        Column(
            "policy",
            "string",
            "who flew: the planner, the reactive teacher, the reactive teacher on the "
            "paper's fixed throttle (paper_teacher, when the task has the chase autothrottle) "
            "or the expert",
            values=("planner", "teacher", "paper_teacher", "expert"),
        ),
        Column(
            "plan",
            "string",
            "the lead's plan: generated (from the seed) or a hand-written "
            "plan's name (aircraft.hand_plans)",
            values=(GENERATED, *HAND_PLANS),
        ),
        Column("seed", "int64", "held-out env seed"),
        *FLIGHT_COLUMNS,
        Column(
            "fallbacks",
            "int64",
            "the planner's decisions that found no finite candidate "
            "and flew the reactive teacher's action (0 for other policies)",
        ),
    ),
    target="expert",
    nonempty=True,
)
