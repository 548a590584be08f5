"""Every setting of every stage, as frozen dataclasses, and the named profiles that bundle them.

`make <stage> PROFILE=name` picks one of PROFILES; each stage records the resolved profile it
ran with in its provenance record (see pipeline.infra.provenance), so that an artifact says how it
was made.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import re
import shlex
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from aircraft.lead import PlanConfig
from aircraft.planner import PlannerConfig
from aircraft.trail_env import HELD_OUT_SEED, SAFETY_NAMES, TrailConfig
from ccwnet import TrainConfig
from pipeline.bounds import check_fields, check_value

__all__ = [
    "PROFILES",
    "REGIMES",
    "CCWNetConfig",
    "DebriefConfig",
    "EvaluateConfig",
    "ExpertConfig",
    "LabelConfig",
    "MatchingConfig",
    "PPOConfig",
    "Profile",
    "ReportConfig",
    "RolloutConfig",
    "from_dict",
    "get_profile",
    "latent_layer_indices",
    "override",
    "override_items",
    "profile_from",
    "resolve_profile",
    "to_json",
]

REGIMES = ("baseline", "causal")
"""The training regimes of CCW-Net runs: alignment weight zero, or the profile's."""


class _Checked:
    """Settings whose every field is checked against pipeline.bounds when they are made."""

    def __post_init__(self) -> None:
        check_fields(self, f"{type(self).__name__}.")


@dataclass(frozen=True)
class PPOConfig(_Checked):
    """PPO fine-tuning of the warm-started expert (stable-baselines3 names)."""

    timesteps: int = 100_000
    """Environment steps of PPO, all processes together."""
    n_steps: int = 256
    """Steps per process between updates."""
    batch_size: int = 256
    """Minibatch size."""
    n_epochs: int = 10
    """Passes over each rollout buffer."""
    learning_rate: float = 5e-5
    """Adam step size, constant (3e-4 lowered the warm start's validation score from the first
    check on)."""
    gamma: float = 0.99
    """Discount per agent step (0.1 s): a horizon of ~10 s."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_range: float = 0.2
    """PPO ratio clip."""
    ent_coef: float = 0.0
    """Entropy bonus."""
    vf_coef: float = 0.5
    """Value-loss weight."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip."""
    target_kl: float | None = None
    """Stop an update's epochs early past this KL."""
    log_std_init: float = -1.2
    """Initial log standard deviation of the Gaussian policy (std ~0.3 of the action range)."""
    value_warmup_updates: int = 10
    """First updates that train only the value network, so that an untrained critic cannot
    tear down the warm-started policy."""
    lagrangian: bool = True
    """Constrained PPO (PPO-Lagrangian): each soft-limit penalty weight is a Lagrange
    multiplier, updated after every rollout from the rollout's mean constraint cost against
    its limit. False: the env's fixed w_safety for every term."""
    cost_limits: tuple[float, ...] = (1e-4, 1e-4, 1e-4, 1e-4)
    """Allowed mean cost per step of each soft-limit term (SAFETY_NAMES order; the cost is the
    term's positive part, in the env's safety units)."""
    multiplier_lr: float = 5.0
    """Multiplier step per unit of (mean cost - limit), per update."""
    multiplier_init: float = 1.0
    """Every multiplier's value before the first update (the env's w_safety)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.cost_limits) != len(SAFETY_NAMES):
            raise ValueError(f"PPOConfig.cost_limits = {self.cost_limits!r}: must be "
                             f"{len(SAFETY_NAMES)} values ({', '.join(SAFETY_NAMES)})")  # fmt: skip


WIDE_TRAINING_PLANS = PlanConfig(segment_s=(8.0, 60.0), bank_deg=(20.0, 75.0), gamma_deg=(3.0, 15.0))
"""The expert's warm-start plans: the task generator's kinds with banks to 75 deg, maneuvers
to 60 s and climbs to 15 deg, so that the student has seen the states of harder maneuvers
than the task draws (the hand-written plans' exact sequences are never trained on)."""


@dataclass(frozen=True)
class ExpertConfig(_Checked):
    """The expert: network shape, the teacher warm start (BC + DAgger) and PPO fine-tuning."""

    seed: int = 0
    """Seed of everything in the stage; training episodes use seeds from here up."""
    coach: str = "planner"
    """Who flies the warm start's first episodes and labels every state the student visits:
    `planner` (the lookahead planner, aircraft.planner) or `teacher` (the reactive law)."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    """The lookahead planner (the coach, and the ceiling shown beside the expert)."""
    train_plan: PlanConfig | None = field(default_factory=lambda: WIDE_TRAINING_PLANS)
    """Random lead plans of the warm start's episodes (BC and DAgger); None: the task's own
    (env.plan). Wider ranges teach the student maneuvers past the task's generator; PPO,
    validation and the held-out flights always fly the task's."""
    hand_plan_seeds: int = 3
    """Initial conditions (seeds held_out_seed up) flown per hand-written lead plan in the
    held-out evaluation."""
    n_envs: int = 8
    """Simulator processes: more than the cores, so that PPO's per-step overhead in the main
    process is shared by more envs (docs/results.md, stage expert)."""
    hidden: tuple[int, ...] = (256, 256)
    """Widths of the policy's hidden layers before the latent."""
    latent_dim: int = 64
    """Width of the policy's last hidden layer, the input of its linear action layer (the
    paper's latent Z; CCW-Net reads the layers in RolloutConfig.latent_layers)."""
    value_hidden: tuple[int, ...] = (128, 128)
    """Widths of the value network's hidden layers (separate from the policy)."""
    bc_episodes: int = 24
    """Coach-flown episodes that seed the imitation dataset."""
    dagger_rounds: int = 10
    """DAgger rounds: fly the current policy, label its states with the coach, refit."""
    dagger_episodes: int = 16
    """Episodes flown per DAgger round."""
    dagger_beta: float = 0.3
    """Probability per step that the coach, not the policy, flies during the first DAgger
    round."""
    dagger_beta_decay: float = 0.5
    """Factor on that probability from one round to the next (DAgger's beta_i = beta p^i), so
    that the late rounds visit, and label, the states the student reaches on its own,
    its failures included."""
    bc_epochs: int = 20
    """Supervised epochs over the aggregated dataset after each round."""
    bc_batch_size: int = 512
    """Supervised minibatch size."""
    bc_learning_rate: float = 1e-3
    """Supervised Adam step size."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO fine-tuning."""
    eval_episodes: int = 20
    """Held-out evaluation flights (seeds held_out_seed up), flown by teacher and expert."""
    validation_seed: int = 9_000
    """Checkpoint selection flies eval_episodes seeds from here up: neither training nor
    held-out."""
    held_out_seed: int = HELD_OUT_SEED
    """The held-out flights start here; no training or validation flight reaches it."""


def latent_layer_indices(latent_layers: tuple[int, ...], depth: int) -> tuple[int, ...]:
    """RolloutConfig.latent_layers as ascending indices from 0 for a policy of `depth` hidden
    layers; ValueError unless they are distinct layers of it and include its last."""
    if not latent_layers or any(not -depth <= i < depth for i in latent_layers):
        raise ValueError(f"latent_layers must name hidden layers of the expert's policy (0 to "
                         f"{depth - 1}, or -1 for the last), got {tuple(latent_layers)!r}")  # fmt: skip
    resolved = tuple(sorted(i % depth for i in latent_layers))
    if len(set(resolved)) != len(resolved) or resolved[-1] != depth - 1:
        raise ValueError(f"latent_layers must name distinct layers, the last (-1) among them, "
                         f"got {tuple(latent_layers)!r}")  # fmt: skip
    return resolved


@dataclass(frozen=True)
class RolloutConfig(_Checked):
    """Logging the frozen expert's flights."""

    samples: int = 100_000
    """Agent steps to log, at least (whole episodes are kept)."""
    seed: int = 1_000
    """Episode e is flown with seed + e (below the expert's validation and held-out seeds)."""
    n_workers: int = 2
    """Simulator processes."""
    action_noise: float = 0.1
    """Std of Gaussian noise added to the flown action, for coverage; y_* logs the expert's
    own (noise-free) action."""
    episodes_per_batch: int = 8
    """Episodes handed to the workers at a time (the order of rows never depends on it)."""
    latent_layers: tuple[int, ...] = (0, -1)
    """The expert's hidden layers whose outputs, side by side, are logged as the latent Z that
    CCW-Net reads (0 = the first, -1 = the last, which must be among them). (-1,) is the
    paper's cut; the first layer carries the concept labels that the last drops, the last keeps
    the wrapper's fidelity (docs/definitions.md, "The latent CCW-Net reads")."""


@dataclass(frozen=True)
class LabelConfig(_Checked):
    """Concept labels from geometry, and the train/validation/test split."""

    val_fraction: float = 0.15
    """Share of the data in the validation split."""
    test_fraction: float = 0.15
    """Share of the data in the test split."""
    split_by: str = "episode"
    """episode: whole flights go to one split, so that neighbouring, nearly identical steps of a
    flight never sit on both sides; sample: rows are split one by one (the paper's protocol)."""
    seed: int = 0
    """Seed of the split."""
    lead_rule: str = "track"
    """track: Lead when the nose points at the lead's path ahead of it, between pure pursuit
    and parallel to the lead (0 < pursuit angle < aspect); line_of_sight: Lead whenever the
    nose is ahead of the line of sight (pursuit angle > 0, under which a chase flying parallel
    in the cone is always Lead). See pipeline.concepts."""
    climb_deadband_deg: float = 0.5
    """Steps whose flight-path angle is within this many degrees of level are unlabelled for
    Climb/Dive (about 250 ft/min at the chase's speed: what a pilot reads as level flight); 0 is
    the paper's rule, Climb iff the angle is > 0 at every step."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.val_fraction + self.test_fraction >= 1.0:
            raise ValueError(f"LabelConfig.val_fraction + test_fraction = "
                             f"{self.val_fraction + self.test_fraction:g}: must be below 1")  # fmt: skip


@dataclass(frozen=True)
class CCWNetConfig(_Checked):
    """Stage `ccwnet`: every head x regime x seed trained on the frozen latent."""

    heads: tuple[str, ...] = ("cbm", "capsule", "attention")
    """Policy heads to wrap."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds per head and regime."""
    lambda_align: float = 0.05
    """lambda_align of the causal regime (the baseline has 0)."""
    workers: int = 2
    """Cohorts trained side by side (processes, one torch thread each)."""
    head_costs: tuple[tuple[str, float], ...] = (("cbm", 1.0), ("capsule", 2.4), ("attention", 1.3))
    """(head, relative seconds of a seed's runs) by which the heads' seeds are split into
    cohorts that keep every worker busy to the end (pipeline.infra.parallel.split_longest_first);
    the ratios of runs.parquet's cohort seconds per seed. They set which runs share a process,
    never what a run learns (a member trains as it would alone, tests/test_cohort.py)."""
    head_logit_scales: tuple[tuple[str, float], ...] = (("attention", 10.0),)
    """(head, logit_scale) for the heads whose runs take another concept logit scale than
    `train`'s (see ccwnet.TrainConfig.logit_scale): the attention head's tanh saturates under
    unscaled logits (docs/definitions.md)."""
    donor_seed: int = 0
    """Seed of the cross-fitting folds and the donor draws that every run shares (stage
    `donors`); a run's own seed sets its initialisation, shuffling and draws from the pool."""
    train: TrainConfig = field(
        default_factory=lambda: TrainConfig(samples=32, grad_clip=5.0, keep="best",
                                            baseline_alignment_every=5)
    )
    """Settings shared by every run (its head, seed and lambda_align are set per run): S = 32
    Monte Carlo draws (not the paper's 8: two estimates of one effect agree far better),
    gradients clipped at norm 5 and the best validated aligning epoch kept (each against a
    run that failed without it: docs/definitions.md and docs/results.md, stage ccwnet)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for head, cost in self.head_costs:
            if head not in self.heads:
                raise ValueError(f"CCWNetConfig.head_costs names {head!r}: must name heads of "
                                 f"{', '.join(self.heads)}")  # fmt: skip
            if not cost > 0.0:
                raise ValueError(f"CCWNetConfig.head_costs of {head} = {cost!r}: must be > 0")
        for head, scale in self.head_logit_scales:
            if head not in self.heads:
                raise ValueError(f"CCWNetConfig.head_logit_scales names {head!r}: must name heads of "
                                 f"{', '.join(self.heads)}")  # fmt: skip
            if not scale > 0.0:
                raise ValueError(f"CCWNetConfig.head_logit_scales of {head} = {scale!r}: must be > 0")

    @property
    def regimes(self) -> dict[str, float]:
        """Regime name -> lambda_align."""
        return dict(zip(REGIMES, (0.0, self.lambda_align), strict=True))

    def run_config(self, head: str, seed: int, lambda_align: float) -> TrainConfig:
        """The TrainConfig of one run: `train` with the run's head, seed, weight and scale."""
        scale = dict(self.head_logit_scales).get(head, self.train.logit_scale)
        return dataclasses.replace(self.train, head=head, seed=seed, lambda_align=lambda_align,
                                   logit_scale=scale)  # fmt: skip


@dataclass(frozen=True)
class MatchingConfig:
    """Stage `donors`: the matching every CCW-Net run on one dataset shares. Not set on its own:
    `Profile.matching` reads it off the ccwnet settings, so that the runs and their donors can
    never disagree, and only these fields (not epochs or seeds) remake the donors."""

    caliper: float
    """Caliper delta on the standardised distance."""
    tau: float
    """Kernel bandwidth."""
    pool_size: int
    """Donors drawn per query, pair and swap (single, joint)."""
    seed: int
    """Seed of the folds and the draws."""


@dataclass(frozen=True)
class EvaluateConfig(_Checked):
    """Stage `evaluate`: test metrics, closed-loop flights and their per-step explanations."""

    explain_seeds: tuple[int, ...] = (0,)
    """Run seeds whose closed-loop flights are explained step by step, for every head and
    regime (each explained run costs one interventional estimate per flown step)."""
    workers: int = 2
    """Processes for the flights and for the per-run estimates (one torch thread each)."""
    interventions: int = 200
    """H5: cases (held-out flight, start time, concept pair) flown per explained run, the same
    cases for every run; 0 = no H5."""
    intervention_window_s: float = 5.0
    """H5: how long each case's intervention is flown, s; its outcome is read at the end."""
    intervention_seed: int = 0
    """H5: seed of the cases' draw."""


@dataclass(frozen=True)
class DebriefConfig(_Checked):
    """`make debrief`: one explained flight as a Tacview replay and a debrief, with what-ifs."""

    run: str = "cbm-causal-s0"
    """The explained run whose flight is debriefed, <head>-<regime>-s<seed>."""
    flight: int = -1
    """The held-out flight seed; -1 = the report's track flight (ReportConfig.track_flight)."""
    whatif: tuple[str, ...] = ()
    """What-if flights, each Concept@start_s:duration_s (e.g. Lag@40:10)."""
    reference_time: str = "2026-01-01T12:00:00Z"
    """The replay's clock at t = 0 (the simulation has no date of its own), ISO 8601 UTC."""
    hold_s: float = 4.0
    """Label changes that do not hold this long are told as one flicker in the debrief's events
    (the replay marks every change)."""


@dataclass(frozen=True)
class ReportConfig(_Checked):
    """Stage `report`: the tests behind the tables and the verdicts on H1-H4."""

    alpha: float = 0.05
    """Significance level of the paired tests (and 1 - the confidence of the intervals)."""
    in_cone_tolerance: float = 0.05
    """H2: the largest drop in mean closed-loop in-cone fraction against the frozen expert
    that still counts as no degradation."""
    mse_tolerance: float = 0.005
    """H3: the largest rise in test MSE against the baseline wrapper that counts as none."""
    accuracy_tolerance: float = 0.01
    """H4: the largest drop in either concept accuracy against the baseline that counts as none."""
    track_flight: int = -1
    """Held-out flight seed drawn in the track and timeline figures; -1 = a typical flight
    with violations: the median, by the causal wrappers' steps outside the cone, of the
    explained flights that have any."""


@dataclass(frozen=True)
class Profile:
    """One named set of settings for the whole pipeline."""

    name: str
    """The profile's name: data go to data/<name>/."""
    env: TrailConfig = field(default_factory=TrailConfig)
    """The extended-trail task."""
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    """Stage `expert`."""
    rollouts: RolloutConfig = field(default_factory=RolloutConfig)
    """Stage `rollouts`."""
    labels: LabelConfig = field(default_factory=LabelConfig)
    """Stage `labels`."""
    ccwnet: CCWNetConfig = field(default_factory=CCWNetConfig)
    """Stage `ccwnet`."""
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    """Stage `evaluate`."""
    report: ReportConfig = field(default_factory=ReportConfig)
    """Stage `report`."""
    debrief: DebriefConfig = field(default_factory=DebriefConfig)
    """`make debrief`."""
    overrides: tuple[str, ...] = ()
    """The key=value settings (`make ... SET=`, `--set`) that made this profile from the named
    one; `name` is then that profile's name with them, so that its data have a folder of their
    own (see `resolve_profile`)."""

    def __post_init__(self) -> None:
        check_fields(self)
        try:
            latent_layer_indices(self.rollouts.latent_layers, len(self.expert.hidden) + 1)
        except ValueError as err:
            raise ValueError(f"RolloutConfig.{err}") from None

    @property
    def base(self) -> str:
        """The named profile this one was made from (itself when there are no overrides)."""
        return self.name.split(OVERRIDE_MARK, 1)[0]

    def make_args(self) -> str:
        """What `make` needs to name this profile: PROFILE=, and SET= for its overrides."""
        if not self.overrides:
            return f"PROFILE={self.name}"
        return f"PROFILE={self.base} SET={shlex.quote(shlex.join(self.overrides))}"

    def stage_args(self) -> str:
        """What `python -m pipeline.stages` needs to name this profile."""
        return f"--profile {self.base}" + "".join(f" --set {shlex.quote(o)}" for o in self.overrides)

    @property
    def latent_width(self) -> int:
        """Width of the latent Z the rollouts log: the widths of RolloutConfig.latent_layers."""
        widths = (*self.expert.hidden, self.expert.latent_dim)
        return sum(widths[i] for i in latent_layer_indices(self.rollouts.latent_layers, len(widths)))

    @property
    def matching(self) -> MatchingConfig:
        """Stage `donors`: the matching settings of the ccwnet runs."""
        train = self.ccwnet.train
        return MatchingConfig(train.caliper, train.tau, train.pool_size, self.ccwnet.donor_seed)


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
        evaluate=EvaluateConfig(interventions=8, intervention_window_s=2.0),
        ccwnet=CCWNetConfig(
            seeds=(0,),
            train=TrainConfig(concept_dim=4, hidden=(16,), epochs=3, warmup_epochs=1, batch_size=128,
                              samples=32, grad_clip=5.0, keep="best"),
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
            train=TrainConfig(epochs=100, warmup_epochs=50, batch_size=256, learning_rate=1e-4,
                              samples=32, grad_clip=5.0, keep="best", val_rows=20_000, compile=True,
                              baseline_alignment_every=5, refresh_fraction=0.5),
        ),
    )


_BUILDERS: dict[str, typing.Callable[[], Profile]] = {"smoke": _smoke, "default": _default, "paper": _paper}


@functools.cache
def _built(name: str) -> Profile:
    try:
        return _BUILDERS[name]()
    except (ValueError, TypeError) as err:  # TypeError: a lower package's check met a wrong type
        raise ValueError(f"profile {name!r} (pipeline/config.py): {err}") from None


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


OVERRIDE_MARK = "+"
"""What joins a profile's name to its overrides in a folder name: data/default+ccwnet.train.epochs-40."""
OVERRIDES_ENV = "CCW_SET"
"""The environment variable through which Make hands SET to every stage (never through a shell
command line, which a value could break out of)."""


def get_profile(name: str) -> Profile:
    """The named profile; a ValueError lists the known names."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    return PROFILES[name]


def to_json(config: Any) -> str:
    """A dataclass (nested ones included) as stable, indented JSON."""
    return json.dumps(dataclasses.asdict(config), indent=2, sort_keys=True) + "\n"


def from_dict(cls: type, data: dict[str, Any], path: str = "") -> Any:
    """The dataclass cls (nested ones included) from its to_json form; ValueError, one line
    naming the setting (`path` its prefix, e.g. "env."), if it does not fit."""
    if not isinstance(data, dict):
        raise ValueError(f"{path.rstrip('.') or cls.__name__} = {data!r}: must be a section of settings")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{path}{sorted(unknown)[0]}: {cls.__name__} has no such setting")
    values = {}
    for k, v in data.items():
        check_value(cls, k, v, f"{path}{k}")
        values[k] = _typed(hints[k], v, f"{path}{k}.")
    return cls(**values)


def _typed(tp: Any, value: Any, path: str = "") -> Any:
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, path)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (types.UnionType, typing.Union):
        if value is None:
            return None
        return _typed(next(a for a in args if a is not type(None)), value, path)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_typed(args[0], v) for v in value)
        return tuple(_typed(a, v) for a, v in zip(args, value, strict=True))
    if tp is float and isinstance(value, int):
        return float(value)
    return value


# ------------------------------------------------------------------ overrides
def setting_keys(cls: type, prefix: str = "") -> list[str]:
    """Every leaf setting of a settings dataclass, as dotted keys (e.g. ccwnet.train.epochs)."""
    keys = []
    for f in dataclasses.fields(cls):
        tp = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(tp):
            keys += setting_keys(tp, f"{prefix}{f.name}.")
        else:
            keys.append(f"{prefix}{f.name}")
    return keys


def _parse(tp: Any, text: str, key: str) -> Any:
    """A command-line value as the field's type; ValueError naming the key."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (types.UnionType, typing.Union):
        if text.strip().lower() in ("none", "null"):
            return None
        return _parse(next(a for a in args if a is not type(None)), text, key)
    if tp is bool:
        value = text.strip().lower()
        if value not in ("true", "false", "1", "0", "yes", "no"):
            raise ValueError(f"{key} = {text!r}: must be true or false")
        return value in ("true", "1", "yes")
    if tp in (int, float):
        try:
            number = float(text)
        except ValueError:
            raise ValueError(f"{key} = {text!r}: must be a number") from None
        if tp is int:
            if not number.is_integer():
                raise ValueError(f"{key} = {text!r}: must be a whole number")
            return int(number)
        return number
    if tp is str:
        return text
    if origin is tuple:
        if text.strip().startswith("["):  # JSON, for tuples of tuples such as head_costs
            try:
                return _typed(tp, json.loads(text))
            except (json.JSONDecodeError, TypeError, ValueError) as err:
                raise ValueError(f"{key} = {text!r}: not a list of the field's values ({err})") from None
        items = [t.strip() for t in text.split(",") if t.strip()]
        return _typed_items(tp, items, key)
    raise ValueError(f"{key}: settings of type {tp} cannot be set from the command line")


def _typed_items(tp: Any, items: list[str], key: str) -> tuple:
    args = typing.get_args(tp)
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(_parse(args[0], i, key) for i in items)
    if len(items) != len(args):
        raise ValueError(f"must be {len(args)} values, got {len(items)}")
    return tuple(_parse(a, i, key) for a, i in zip(args, items, strict=True))


def override(config: Any, items: list[str] | tuple[str, ...]) -> Any:
    """The settings dataclass `config` with `key=value` items applied (dotted keys into nested
    settings, values typed from the fields); ValueError, one line, naming the bad item and,
    for an unknown key, the closest known ones."""
    import difflib

    known = [k for k in setting_keys(type(config)) if k != "name"]  # a profile's is its folder's
    changes: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"{item!r}: write a setting as key=value, e.g. {known[0]}=...")
        if key not in known:  # a leaf name alone (epochs: ccwnet.train.epochs), else a typo
            close = [k for k in known if k.rsplit(".", 1)[-1] == key.rsplit(".", 1)[-1]][:3]
            close = close or difflib.get_close_matches(key, known, n=3, cutoff=0.5)
            hint = f"; did you mean {' or '.join(close)}?" if close else ""
            raise ValueError(f"unknown setting {key!r}{hint}")
        changes[key] = text
    return _apply(config, changes, "")


def _apply(config: Any, changes: dict[str, str], prefix: str) -> Any:
    hints = typing.get_type_hints(type(config))
    values: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(hints[f.name]):
            mine = {k: v for k, v in changes.items() if k.startswith(key + ".")}
            if mine:
                values[f.name] = _apply(getattr(config, f.name), mine, key + ".")
        elif key in changes:
            values[f.name] = _parse(hints[f.name], changes[key], key)
            check_value(type(config), f.name, values[f.name], key)
    if not values:
        return config
    try:
        return dataclasses.replace(config, **values)
    except ValueError as err:
        raise ValueError(f"{', '.join(f'{prefix}{k}' for k in values)}: {err}") from None


def override_items(text: str) -> tuple[str, ...]:
    """SET's text as key=value items: separated by spaces, a value with spaces quoted
    (SET="a=1 ccwnet.head_costs='[[\\"cbm\\", 1.0]]'")."""
    try:
        return tuple(shlex.split(text))
    except ValueError as err:
        raise ValueError(f"SET={text!r}: {err}") from None


def _folder_name(name: str, items: tuple[str, ...]) -> str:
    """data/<this>: the profile's name and what changed, in characters safe in a path and in a
    Make target; a short hash when that would be long."""
    slug = OVERRIDE_MARK.join(re.sub(r"[^A-Za-z0-9._,-]+", "_", i.replace("=", "-", 1)) for i in items)
    if len(slug) > 80:
        slug = "set-" + hashlib.sha256("\n".join(items).encode()).hexdigest()[:10]
    return f"{name}{OVERRIDE_MARK}{slug}"


def resolve_profile(name: str, overrides: tuple[str, ...] | list[str] = ()) -> Profile:
    """The named profile with key=value overrides applied and named for its own data folder
    (ValueError, one line, for an unknown profile, key or value)."""
    base = get_profile(name)
    items = tuple(dict.fromkeys(i.strip() for i in overrides if i.strip()))
    if not items:
        return base
    changed = override(base, items)
    return dataclasses.replace(changed, name=_folder_name(base.name, items), overrides=items)


def profile_from(name: str, sets: list[str] | None = None) -> Profile:
    """The profile a command names: `name` with the `--set` items given, else with those Make
    hands over in OVERRIDES_ENV (ValueError, one line, when any is wrong)."""
    import os

    texts = sets if sets else [os.environ.get(OVERRIDES_ENV, "")]
    return resolve_profile(name, [i for t in texts for i in override_items(t)])
