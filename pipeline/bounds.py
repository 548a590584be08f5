"""What each setting may be: its type (from the field's annotation) and its range, checked in one
place wherever a value enters (pipeline/config.py's profiles, a stage's record, SET= and --set).

A bad value is one line naming the setting, the value and what it must be:
`env.episode_s = -5.0: must be > 0 s`. RULES holds a rule for every field of every settings
class a Profile reaches (tests/test_bounds.py checks that none is missing); the classes' own
`__post_init__` checks stay for what relates two fields.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from aircraft.planner import COACHES, GUIDES
from ccwnet.config import KEEP
from ccwnet.model import HEADS
from pipeline.concepts import LEAD_RULES

__all__ = ["RULES", "Rule", "check_fields", "check_value"]


@dataclass(frozen=True)
class Rule:
    """A test on a value already of its field's type, and what it says the value must be."""

    test: Callable[[Any], bool]
    text: str


def _unit(unit: str) -> str:
    return f" {unit}" if unit else ""


def gt(low: float, unit: str = "") -> Rule:
    return Rule(lambda v: v > low, f"> {low:g}{_unit(unit)}")


def ge(low: float, unit: str = "") -> Rule:
    return Rule(lambda v: v >= low, f">= {low:g}{_unit(unit)}")


def between(low: float, high: float, unit: str = "", *, open_low: bool = False,
            open_high: bool = False) -> Rule:  # fmt: skip
    """low <= v <= high, either end open."""
    left, right = "(" if open_low else "[", ")" if open_high else "]"
    return Rule(lambda v: (v > low if open_low else v >= low) and (v < high if open_high else v <= high),
                f"in {left}{low:g}, {high:g}{right}{_unit(unit)}")  # fmt: skip


def one_of(*options: str) -> Rule:
    return Rule(lambda v: v in options, "one of " + ", ".join(options))


def span(rule: Rule, strict: bool = False) -> Rule:
    """A (low, high) pair, each end under `rule`, low below (or at) high."""
    order = "<" if strict else "<="
    return Rule(lambda v: all(rule.test(x) for x in v) and (v[0] < v[1] if strict else v[0] <= v[1]),
                f"(low, high) with low {order} high, each {rule.text}")  # fmt: skip


def each(rule: Rule, nonempty: bool = True) -> Rule:
    return Rule(lambda v: (len(v) > 0 or not nonempty) and all(rule.test(x) for x in v),
                ("one or more values, each " if nonempty else "values, each ") + rule.text)  # fmt: skip


def distinct(rule: Rule) -> Rule:
    return Rule(lambda v: len(v) > 0 and len(set(v)) == len(v) and all(rule.test(x) for x in v),
                "distinct values, one or more, each " + rule.text)  # fmt: skip


ANY = Rule(lambda v: True, "")
"""Any value of the field's type (seeds, signed weights)."""
POSITIVE = gt(0)
COUNT = ge(1)
SEED = ge(0)
SHARE = between(0, 1)
WEIGHT = ge(0)
DURATION = gt(0, "s")
FEET = ge(0, "ft")

RULES: dict[str, dict[str, Rule]] = {
    "Profile": {"name": ANY, "overrides": ANY},
    "TrailConfig": {
        "sim_hz": Rule(lambda v: v in (60, 120), "60 or 120 Hz"),
        "agent_hz": gt(0, "Hz"),
        "episode_s": DURATION,
        "lead_alt_ft": span(gt(0, "ft")),
        "lead_speed_fps": span(gt(0, "ft/s")),
        "range_ft": span(gt(0, "ft")),
        "aspect_deg": span(between(0, 180, "deg")),
        "azimuth_deg": span(between(-360, 360, "deg")),
        "speed_offset_fps": span(ANY),
        "chase_throttle_margin": between(0, 0.5),
        "lead_throttle_margin": between(0, 0.5),
        "chase_autothrottle": ANY,
        "autothrottle_k_range": ge(0, "(ft/s)/ft"),
        "autothrottle_max_offset_fps": ge(0, "ft/s"),
        "lead_autothrottle": ANY,
        "max_delta_nz": gt(0, "g per step"),
        "max_delta_p_rps": gt(0, "rad/s per step"),
        "nz_cmd_range": span(ANY, strict=True),
        "p_cmd_max_rps": gt(0, "rad/s"),
        "altitude_floor_ft": FEET,
        "ground_ft": FEET,
        "min_separation_ft": FEET,
        "collision_ft": FEET,
        "lost_lead_ft": gt(0, "ft"),
        "nz_soft": span(ANY, strict=True),
        "nz_hard": span(ANY, strict=True),
        "alpha_soft_deg": gt(0, "deg"),
        "alpha_hard_deg": gt(0, "deg"),
        "w_in_cone": WEIGHT,
        "w_center": WEIGHT,
        "w_action": WEIGHT,
        "w_safety": WEIGHT,
        "termination_penalty": WEIGHT,
    },
    "Cone": {
        "min_aspect_deg": between(0, 180, "deg"),
        "max_aspect_deg": between(0, 180, "deg"),
        "min_range_ft": FEET,
        "max_range_ft": gt(0, "ft"),
    },
    "PlanConfig": {
        "duration_s": DURATION,
        "lead_in_s": span(ge(0, "s")),
        "segment_s": span(gt(0, "s")),
        "bank_deg": span(between(0, 90, "deg")),
        "gamma_deg": span(between(0, 45, "deg")),
        "alt_band_ft": span(gt(0, "ft"), strict=True),
        "weights": each(WEIGHT),
    },
    "ExpertConfig": {
        "seed": SEED,
        "coach": one_of(*COACHES),
        "train_plan": ANY,
        "hand_plan_seeds": ge(0),
        "n_envs": COUNT,
        "hidden": each(COUNT),
        "latent_dim": COUNT,
        "value_hidden": each(COUNT),
        "bc_episodes": COUNT,
        "dagger_rounds": ge(0),
        "dagger_episodes": COUNT,
        "dagger_beta": SHARE,
        "dagger_beta_decay": SHARE,
        "bc_epochs": COUNT,
        "bc_batch_size": COUNT,
        "bc_learning_rate": POSITIVE,
        "eval_episodes": COUNT,
        "validation_seed": SEED,
        "held_out_seed": SEED,
    },
    "PlannerConfig": {
        "horizon_s": DURATION,
        "knot_s": DURATION,
        "samples": ge(2),
        "teacher_share": SHARE,
        "guide": one_of(*GUIDES),
        "teacher_refresh_s": DURATION,
        "nz_sigma": ge(0, "g"),
        "bank_sigma_deg": ge(0, "deg"),
        "temperature": POSITIVE,
        "nz_range": span(ANY, strict=True),
        "k_bank": ge(0),
        "shrink": between(0, 1, open_high=True),
        "w_outside": WEIGHT,
        "w_excursion": WEIGHT,
        "w_center": WEIGHT,
        "w_action": WEIGHT,
        "w_energy": WEIGHT,
        "w_floor": WEIGHT,
        "seed": SEED,
    },
    "ChaseModel": {
        "nz_wn": gt(0, "rad/s"),
        "nz_zeta": POSITIVE,
        "roll_lag": gt(0, "s"),
        "thrust": ANY,
        "induced": ANY,
        "throttle_gain": POSITIVE,
        "throttle_accel": Rule(lambda v: v[0] < 0 < v[1], "(< 0, > 0) ft/s^2"),
        "substeps": COUNT,
    },
    "PPOConfig": {
        "timesteps": ge(0),
        "n_steps": COUNT,
        "batch_size": ge(2),
        "n_epochs": COUNT,
        "learning_rate": POSITIVE,
        "gamma": between(0, 1),
        "gae_lambda": between(0, 1),
        "clip_range": POSITIVE,
        "ent_coef": WEIGHT,
        "vf_coef": WEIGHT,
        "max_grad_norm": POSITIVE,
        "target_kl": POSITIVE,
        "log_std_init": ANY,
        "value_warmup_updates": ge(0),
        "lagrangian": ANY,
        "cost_limits": each(WEIGHT),
        "multiplier_lr": WEIGHT,
        "multiplier_init": WEIGHT,
    },
    "RolloutConfig": {
        "samples": COUNT,
        "seed": SEED,
        "n_workers": COUNT,
        "action_noise": ge(0),
        "episodes_per_batch": COUNT,
        "latent_layers": each(ANY),
    },
    "LabelConfig": {
        "val_fraction": between(0, 1, open_low=True, open_high=True),
        "test_fraction": between(0, 1, open_low=True, open_high=True),
        "split_by": one_of("episode", "sample"),
        "seed": SEED,
        "lead_rule": one_of(*LEAD_RULES),
        "climb_deadband_deg": between(0, 90, "deg"),
    },
    "CCWNetConfig": {
        "heads": distinct(one_of(*HEADS)),
        "seeds": distinct(SEED),
        "lambda_align": WEIGHT,
        "workers": COUNT,
        "head_costs": each(ANY),
        "head_logit_scales": each(ANY, nonempty=False),
        "donor_seed": SEED,
    },
    "TrainConfig": {
        "head": one_of(*HEADS),
        "concept_dim": COUNT,
        "hidden": each(COUNT),
        "capsules": COUNT,
        "routing_iters": COUNT,
        "logit_scale": POSITIVE,
        "epochs": COUNT,
        "warmup_epochs": ge(0),
        "batch_size": COUNT,
        "learning_rate": POSITIVE,
        "lambda_cls": WEIGHT,
        "lambda_align": WEIGHT,
        "samples": COUNT,
        "pool_size": COUNT,
        "caliper": POSITIVE,
        "tau": POSITIVE,
        "refresh_fraction": between(0, 1, open_low=True),
        "grad_clip": WEIGHT,
        "val_rows": ge(0),
        "baseline_alignment_every": COUNT,
        "keep": one_of(*KEEP),
        "checkpoint_every": COUNT,
        "seed": SEED,
        "device": ANY,
        "compile": ANY,
        "chunk_rows": COUNT,
    },
    "EvaluateConfig": {
        "explain_seeds": distinct(SEED),
        "workers": COUNT,
        "interventions": ge(0),
        "intervention_window_s": DURATION,
        "intervention_seed": SEED,
    },
    "ReportConfig": {
        "alpha": between(0, 1, open_low=True, open_high=True),
        "in_cone_tolerance": SHARE,
        "mse_tolerance": WEIGHT,
        "accuracy_tolerance": SHARE,
        "track_flight": Rule(lambda v: v >= 0 or v == -1, "a held-out flight seed, or -1"),
    },
    "DebriefConfig": {
        "run": ANY,
        "flight": Rule(lambda v: v >= 0 or v == -1, "a held-out flight seed, or -1"),
        "whatif": each(ANY, nonempty=False),
        "reference_time": ANY,
        "hold_s": ge(0, "s"),
    },
}

def _type_error(tp: Any, value: Any) -> str | None:
    """What the value must be, if it is not of type tp (None when it is)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _type_error(inner[0], value) if len(inner) == 1 else None
    if tp is bool:
        return None if isinstance(value, bool) else "true or false"
    if tp is int:
        return None if isinstance(value, int) and not isinstance(value, bool) else "a whole number"
    if tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        return None if ok else "a finite number"
    if tp is str:
        return None if isinstance(value, str) else "text"
    if origin is tuple:
        if not isinstance(value, (tuple, list)):
            return "a list of values"
        if len(args) == 2 and args[1] is Ellipsis:
            items = [(args[0], v) for v in value]
        elif len(value) != len(args):
            return f"{len(args)} values"
        else:
            items = list(zip(args, value, strict=True))
        for sub, v in items:
            if (why := _type_error(sub, v)) is not None:
                return f"a list of values, each {why}"
        return None
    if dataclasses.is_dataclass(tp):
        return None if isinstance(value, (dict, tp)) else "a section of settings"
    return None


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def check_value(cls: type, name: str, value: Any, path: str) -> None:
    """ValueError, one line, unless `value` may be field `name` of settings class `cls`:
    `<path> = <value>: must be <what>`."""
    tp = _hints(cls)[name]
    why = _type_error(tp, value)
    if why is None and not dataclasses.is_dataclass(tp) and value is not None:
        rule = RULES[cls.__name__][name]
        why = None if rule.test(value) else rule.text
    if why is not None:
        raise ValueError(f"{path} = {value!r}: must be {why}")


def check_fields(config: Any, path: str = "") -> None:
    """check_value for every field of a settings dataclass, nested ones included."""
    hints = _hints(type(config))
    for f in dataclasses.fields(config):
        value, key = getattr(config, f.name), f"{path}{f.name}"
        if dataclasses.is_dataclass(hints[f.name]) or dataclasses.is_dataclass(value):
            if value is not None:
                check_fields(value, key + ".")
        else:
            check_value(type(config), f.name, value, key)
