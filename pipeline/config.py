"""Every setting of every stage, as frozen settings classes (each field's rule in its
annotation, see fieldrules), bundled into a Profile.

The named profiles are pipeline.profiles'; `make <stage> PROFILE=name` picks one, and each stage
records the resolved profile it ran with in its provenance record (see
pipeline.infra.provenance), so that an artifact says how it was made.
"""

from __future__ import annotations

import dataclasses
import shlex
from dataclasses import field
from typing import Annotated, Literal

from annotated_types import Ge, Gt, Interval, Le, Predicate, Unit

from aircraft.lead import PlanConfig
from aircraft.planner import COACHES, PlannerConfig
from aircraft.trail_env import HELD_OUT_SEED, SAFETY_NAMES, TrailConfig
from ccwnet import HEADS, TrainConfig
from fieldrules import Distinct, Free, NonEmpty, settings
from pipeline.concepts import LEAD_RULES

__all__ = [
    "OVERRIDE_MARK",
    "PER_RUN",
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
    "held_out_or_default",
    "latent_layer_indices",
]

OVERRIDE_MARK = "+"
"""What joins a profile's name to its overrides in a folder name: data/default+ccwnet.train.epochs-40."""

REGIMES = ("baseline", "causal")
"""The training regimes of CCW-Net runs: alignment weight zero, or the profile's."""


def held_out_or_default(seed: int) -> bool:
    """a held-out flight seed, or -1"""
    return seed >= 0 or seed == -1


@settings
class PPOConfig:
    """PPO fine-tuning of the warm-started expert (stable-baselines3 names)."""

    timesteps: Annotated[int, Ge(0)] = 100_000
    """Environment steps of PPO, all processes together."""
    n_steps: Annotated[int, Ge(1)] = 256
    """Steps per process between updates."""
    batch_size: Annotated[int, Ge(2)] = 256
    """Minibatch size."""
    n_epochs: Annotated[int, Ge(1)] = 10
    """Passes over each rollout buffer."""
    learning_rate: Annotated[float, Gt(0)] = 5e-5
    """Adam step size, constant (3e-4 lowered the warm start's validation score from the first
    check on)."""
    gamma: Annotated[float, Interval(ge=0, le=1)] = 0.99
    """Discount per agent step (0.1 s): a horizon of ~10 s."""
    gae_lambda: Annotated[float, Interval(ge=0, le=1)] = 0.95
    """GAE lambda."""
    clip_range: Annotated[float, Gt(0)] = 0.2
    """PPO ratio clip."""
    ent_coef: Annotated[float, Ge(0)] = 0.0
    """Entropy bonus."""
    vf_coef: Annotated[float, Ge(0)] = 0.5
    """Value-loss weight."""
    max_grad_norm: Annotated[float, Gt(0)] = 0.5
    """Gradient-norm clip."""
    target_kl: Annotated[float, Gt(0)] | None = None
    """Stop an update's epochs early past this KL."""
    log_std_init: Annotated[float, Free()] = -1.2
    """Initial log standard deviation of the Gaussian policy (std ~0.3 of the action range)."""
    value_warmup_updates: Annotated[int, Ge(0)] = 10
    """First updates that train only the value network, so that an untrained critic cannot
    tear down the warm-started policy."""
    lagrangian: bool = True
    """Constrained PPO (PPO-Lagrangian): each soft-limit penalty weight is a Lagrange
    multiplier, updated after every rollout from the rollout's mean constraint cost against
    its limit. False: the env's fixed w_safety for every term."""
    cost_limits: NonEmpty[Annotated[float, Ge(0)]] = (1e-4, 1e-4, 1e-4, 1e-4)
    """Allowed mean cost per step of each soft-limit term (SAFETY_NAMES order; the cost is the
    term's positive part, in the env's safety units)."""
    multiplier_lr: Annotated[float, Ge(0)] = 5.0
    """Multiplier step per unit of (mean cost - limit), per update."""
    multiplier_init: Annotated[float, Ge(0)] = 1.0
    """Every multiplier's value before the first update (the env's w_safety)."""

    def __post_init__(self) -> None:
        if len(self.cost_limits) != len(SAFETY_NAMES):
            raise ValueError(
                f"PPOConfig.cost_limits = {self.cost_limits!r}: must be "
                f"{len(SAFETY_NAMES)} values ({', '.join(SAFETY_NAMES)})"
            )


WIDE_TRAINING_PLANS = PlanConfig(
    segment_s=(8.0, 60.0), bank_deg=(20.0, 75.0), gamma_deg=(3.0, 15.0)
)
"""The expert's warm-start plans: the task generator's kinds with banks to 75 deg, maneuvers
to 60 s and climbs to 15 deg, so that the student has seen the states of harder maneuvers
than the task draws (the hand-written plans' exact sequences are never trained on)."""


@settings
class ExpertConfig:
    """The expert: network shape, the teacher warm start (BC + DAgger) and PPO fine-tuning."""

    seed: Annotated[int, Ge(0)] = 0
    """Seed of everything in the stage; training episodes use seeds from here up."""
    coach: Literal[COACHES] = "planner"
    """Who flies the warm start's first episodes and labels every state the student visits:
    `planner` (the lookahead planner, aircraft.planner) or `teacher` (the reactive law)."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    """The lookahead planner (the coach, and the ceiling shown beside the expert)."""
    train_plan: PlanConfig | None = field(default_factory=lambda: WIDE_TRAINING_PLANS)
    """Random lead plans of the warm start's episodes (BC and DAgger); None: the task's own
    (env.plan). Wider ranges teach the student maneuvers past the task's generator; PPO,
    validation and the held-out flights always fly the task's."""
    hand_plan_seeds: Annotated[int, Ge(0)] = 3
    """Initial conditions (seeds held_out_seed up) flown per hand-written lead plan in the
    held-out evaluation."""
    n_envs: Annotated[int, Ge(1)] = 8
    """Simulator processes: more than the cores, so that PPO's per-step overhead in the main
    process is shared by more envs (docs/results.md, stage expert)."""
    hidden: NonEmpty[Annotated[int, Ge(1)]] = (256, 256)
    """Widths of the policy's hidden layers before the latent."""
    latent_dim: Annotated[int, Ge(1)] = 64
    """Width of the policy's last hidden layer, the input of its linear action layer (the
    paper's latent Z; CCW-Net reads the layers in RolloutConfig.latent_layers)."""
    value_hidden: NonEmpty[Annotated[int, Ge(1)]] = (128, 128)
    """Widths of the value network's hidden layers (separate from the policy)."""
    bc_episodes: Annotated[int, Ge(1)] = 24
    """Coach-flown episodes that seed the imitation dataset."""
    dagger_rounds: Annotated[int, Ge(0)] = 10
    """DAgger rounds: fly the current policy, label its states with the coach, refit."""
    dagger_episodes: Annotated[int, Ge(1)] = 16
    """Episodes flown per DAgger round."""
    dagger_beta: Annotated[float, Interval(ge=0, le=1)] = 0.3
    """Probability per step that the coach, not the policy, flies during the first DAgger
    round."""
    dagger_beta_decay: Annotated[float, Interval(ge=0, le=1)] = 0.5
    """Factor on that probability from one round to the next (DAgger's beta_i = beta p^i), so
    that the late rounds visit, and label, the states the student reaches on its own,
    its failures included."""
    bc_epochs: Annotated[int, Ge(1)] = 20
    """Supervised epochs over the aggregated dataset after each round."""
    bc_batch_size: Annotated[int, Ge(1)] = 512
    """Supervised minibatch size."""
    bc_learning_rate: Annotated[float, Gt(0)] = 1e-3
    """Supervised Adam step size."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO fine-tuning."""
    eval_episodes: Annotated[int, Ge(1)] = 20
    """Held-out evaluation flights (seeds held_out_seed up), flown by teacher and expert."""
    validation_seed: Annotated[int, Ge(0)] = 9_000
    """Checkpoint selection flies eval_episodes seeds from here up: neither training nor
    held-out."""
    held_out_seed: Annotated[int, Ge(0)] = HELD_OUT_SEED
    """The held-out flights start here; no training or validation flight reaches it."""


def latent_layer_indices(latent_layers: tuple[int, ...], depth: int) -> tuple[int, ...]:
    """RolloutConfig.latent_layers as ascending indices from 0 for a policy of `depth` hidden
    layers; ValueError unless they are distinct layers of it and include its last."""
    if not latent_layers or any(not -depth <= i < depth for i in latent_layers):
        raise ValueError(
            f"latent_layers must name hidden layers of the expert's policy (0 to "
            f"{depth - 1}, or -1 for the last), got {tuple(latent_layers)!r}"
        )
    resolved = tuple(sorted(i % depth for i in latent_layers))
    if len(set(resolved)) != len(resolved) or resolved[-1] != depth - 1:
        raise ValueError(
            f"latent_layers must name distinct layers, the last (-1) among them, "
            f"got {tuple(latent_layers)!r}"
        )
    return resolved


@settings
class RolloutConfig:
    """Logging the frozen expert's flights."""

    samples: Annotated[int, Ge(1)] = 100_000
    """Agent steps to log, at least (whole episodes are kept)."""
    seed: Annotated[int, Ge(0)] = 1_000
    """Episode e is flown with seed + e (below the expert's validation and held-out seeds)."""
    n_workers: Annotated[int, Ge(1)] = 2
    """Simulator processes."""
    action_noise: Annotated[float, Ge(0)] = 0.1
    """Std of Gaussian noise added to the flown action, for coverage; y_* logs the expert's
    own (noise-free) action."""
    episodes_per_batch: Annotated[int, Ge(1)] = 8
    """Episodes handed to the workers at a time (the order of rows never depends on it)."""
    latent_layers: NonEmpty[int] = (0, -1)
    """The expert's hidden layers whose outputs, side by side, are logged as the latent Z that
    CCW-Net reads (0 = the first, -1 = the last, which must be among them). (-1,) is the
    paper's cut; the first layer carries the concept labels that the last drops, the last keeps
    the wrapper's fidelity (docs/definitions.md, "The latent CCW-Net reads")."""


@settings
class LabelConfig:
    """Concept labels from geometry, and the train/validation/test split."""

    val_fraction: Annotated[float, Interval(gt=0, lt=1)] = 0.15
    """Share of the data in the validation split."""
    test_fraction: Annotated[float, Interval(gt=0, lt=1)] = 0.15
    """Share of the data in the test split."""
    split_by: Literal["episode", "sample"] = "episode"
    """episode: whole flights go to one split, so that neighbouring, nearly identical steps of a
    flight never sit on both sides; sample: rows are split one by one (the paper's protocol)."""
    seed: Annotated[int, Ge(0)] = 0
    """Seed of the split."""
    lead_rule: Literal[LEAD_RULES] = "track"
    """track: Lead when the nose points at the lead's path ahead of it, between pure pursuit
    and parallel to the lead (0 < pursuit angle < aspect); line_of_sight: Lead whenever the
    nose is ahead of the line of sight (pursuit angle > 0, under which a chase flying parallel
    in the cone is always Lead). See pipeline.concepts."""
    climb_deadband_deg: Annotated[float, Interval(ge=0, le=90), Unit("deg")] = 0.5
    """Steps whose flight-path angle is within this many degrees of level are unlabelled for
    Climb/Dive (about 250 ft/min at the chase's speed: what a pilot reads as level flight); 0 is
    the paper's rule, Climb iff the angle is > 0 at every step."""

    def __post_init__(self) -> None:
        if self.val_fraction + self.test_fraction >= 1.0:
            raise ValueError(
                f"LabelConfig.val_fraction + test_fraction = "
                f"{self.val_fraction + self.test_fraction:g}: must be below 1"
            )


PER_RUN = {"head": "heads", "seed": "seeds", "lambda_align": "lambda_align"}
"""The fields of CCWNetConfig.train that every run replaces, and the setting each comes from:
left at TrainConfig's defaults, so that no setting is accepted and then silently replaced."""


@settings
class CCWNetConfig:
    """Stage `ccwnet`: every head x regime x seed trained on the frozen latent."""

    heads: Distinct[Literal[HEADS]] = ("cbm", "capsule", "attention")
    """Policy heads to wrap."""
    seeds: Distinct[Annotated[int, Ge(0)]] = (0, 1, 2)
    """Seeds per head and regime."""
    lambda_align: Annotated[float, Ge(0)] = 0.05
    """lambda_align of the causal regime (the baseline has 0)."""
    workers: Annotated[int, Ge(1)] = 2
    """Cohorts trained side by side (processes, one torch thread each)."""
    head_costs: NonEmpty[tuple[Literal[HEADS], Annotated[float, Gt(0)]]] = (
        ("cbm", 1.0),
        ("capsule", 2.4),
        ("attention", 1.3),
    )
    """(head, relative seconds of a seed's runs) by which the heads' seeds are split into
    cohorts that keep every worker busy to the end (pipeline.infra.parallel.split_longest_first);
    the ratios of runs.parquet's cohort seconds per seed. They set which runs share a process,
    never what a run learns (a member trains as it would alone, tests/test_cohort.py)."""
    head_logit_scales: tuple[tuple[Literal[HEADS], Annotated[float, Gt(0)]], ...] = (
        ("attention", 10.0),
    )
    """(head, logit_scale) for the heads whose runs take another concept logit scale than
    `train`'s (see ccwnet.TrainConfig.logit_scale): the attention head's tanh saturates under
    unscaled logits (docs/definitions.md)."""
    donor_seed: Annotated[int, Ge(0)] = 0
    """Seed of the cross-fitting folds and the donor draws that every run shares (stage
    `donors`); a run's own seed sets its initialisation, shuffling and draws from the pool."""
    train: TrainConfig = field(
        default_factory=lambda: TrainConfig(
            samples=32, grad_clip=5.0, keep="best", baseline_alignment_every=5
        )
    )
    """Settings shared by every run (its head, seed and lambda_align are set per run): S = 32
    Monte Carlo draws (not the paper's 8: two estimates of one effect agree far better),
    gradients clipped at norm 5 and the best validated aligning epoch kept (each against a
    run that failed without it: docs/definitions.md and docs/results.md, stage ccwnet)."""

    def __post_init__(self) -> None:
        for name in ("head_costs", "head_logit_scales"):
            for head, _ in getattr(self, name):
                if head not in self.heads:
                    raise ValueError(
                        f"CCWNetConfig.{name} names {head!r}: must name heads of "
                        f"{', '.join(self.heads)}"
                    )
        unset = TrainConfig()
        for name, source in PER_RUN.items():
            if getattr(self.train, name) != getattr(unset, name):
                raise ValueError(
                    f"CCWNetConfig.train.{name} = {getattr(self.train, name)!r}: set "
                    f"per run from ccwnet.{source}; change that instead"
                )

    @property
    def regimes(self) -> dict[str, float]:
        """Regime name -> lambda_align."""
        return dict(zip(REGIMES, (0.0, self.lambda_align), strict=True))

    def run_config(self, head: str, seed: int, lambda_align: float) -> TrainConfig:
        """The TrainConfig of one run: `train` with the run's head, seed, weight and scale."""
        scale = dict(self.head_logit_scales).get(head, self.train.logit_scale)
        return dataclasses.replace(
            self.train, head=head, seed=seed, lambda_align=lambda_align, logit_scale=scale
        )


@settings
class MatchingConfig:
    """Stage `donors`: the matching every CCW-Net run on one dataset shares. Not set on its own:
    `Profile.matching` reads it off the ccwnet settings, so that the runs and their donors can
    never disagree, and only these fields (not epochs or seeds) remake the donors."""

    caliper: Annotated[float, Gt(0)]
    """Caliper delta on the standardised distance."""
    tau: Annotated[float, Gt(0)]
    """Kernel bandwidth."""
    pool_size: Annotated[int, Ge(1)]
    """Donors drawn per query, pair and swap (single, joint)."""
    seed: Annotated[int, Ge(0)]
    """Seed of the folds and the draws."""


@settings
class EvaluateConfig:
    """Stage `evaluate`: test metrics, closed-loop flights and their per-step explanations."""

    explain_seeds: Distinct[Annotated[int, Ge(0)]] = (0,)
    """Run seeds whose closed-loop flights are explained step by step, for every head and
    regime (each explained run costs one interventional estimate per flown step)."""
    workers: Annotated[int, Ge(1)] = 2
    """Processes for the flights and for the per-run estimates (one torch thread each)."""
    interventions: Annotated[int, Ge(0)] = 200
    """H5: cases (held-out flight, start time, concept pair) flown per explained run, the same
    cases for every run; 0 = no H5."""
    intervention_window_s: Annotated[float, Gt(0), Unit("s")] = 5.0
    """H5: how long each case's intervention is flown, s; its outcome is read at the end."""
    intervention_seed: Annotated[int, Ge(0)] = 0
    """H5: seed of the cases' draw."""
    counterfactual_steps: Annotated[int, Ge(0)] = 2000
    """H6: test steps (complete rows, drawn without replacement) whose concept counterfactuals
    the frozen expert answers, each edited once per pair (eval/counterfactuals.parquet); 0 =
    none."""
    counterfactual_margin_deg: Annotated[float, Gt(0), Unit("deg")] = 1.0
    """H6: how far past its label's boundary an edit lands (pursuit angle; flight-path angle
    past the Climb/Dive deadband)."""
    counterfactual_max_turn_deg: Annotated[float, Gt(0), Le(180), Unit("deg")] = 45.0
    """H6: the largest rotation of the chase's velocity and attitude an edit may make; a step
    that needs more is skipped (and counted)."""
    counterfactual_seed: Annotated[int, Ge(0)] = 0
    """H6: seed of the steps' draw and of the matching estimate's donor draws."""


@settings
class DebriefConfig:
    """`make debrief`: one explained flight as a Tacview replay and a debrief, with what-ifs."""

    run: Annotated[str, Free()] = "cbm-causal-s0"
    """The explained run whose flight is debriefed, <head>-<regime>-s<seed>."""
    flight: Annotated[int, Predicate(held_out_or_default)] = -1
    """The held-out flight seed; -1 = the report's track flight (ReportConfig.track_flight)."""
    whatif: Annotated[tuple[str, ...], Free()] = ()
    """What-if flights, each Concept@start_s:duration_s (e.g. Lag@40:10)."""
    reference_time: Annotated[str, Free()] = "2026-01-01T12:00:00Z"
    """The replay's clock at t = 0 (the simulation has no date of its own), ISO 8601 UTC."""
    hold_s: Annotated[float, Ge(0), Unit("s")] = 4.0
    """Label changes that do not hold this long are told as one flicker in the debrief's events
    (the replay marks every change)."""


@settings
class ReportConfig:
    """Stage `report`: the tests behind the tables and the verdicts on H1-H4."""

    alpha: Annotated[float, Interval(gt=0, lt=1)] = 0.05
    """Significance level of the paired tests (and 1 - the confidence of the intervals)."""
    in_cone_tolerance: Annotated[float, Interval(ge=0, le=1)] = 0.05
    """H2: the largest drop in mean closed-loop in-cone fraction against the frozen expert
    that still counts as no degradation."""
    mse_tolerance: Annotated[float, Ge(0)] = 0.005
    """H3: the largest rise in test MSE against the baseline wrapper that counts as none."""
    accuracy_tolerance: Annotated[float, Interval(ge=0, le=1)] = 0.01
    """H4: the largest drop in either concept accuracy against the baseline that counts as none."""
    track_flight: Annotated[int, Predicate(held_out_or_default)] = -1
    """Held-out flight seed drawn in the track and timeline figures; -1 = a typical flight
    with violations: the median, by the causal wrappers' steps outside the cone, of the
    explained flights that have any."""


@settings
class Profile:
    """One named set of settings for the whole pipeline."""

    name: Annotated[str, Free()]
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
    overrides: Annotated[tuple[str, ...], Free()] = ()
    """The key=value settings (`make ... SET=`, `--set`) that made this profile from the named
    one; `name` is then that profile's name with them, so that its data have a folder of their
    own (see `resolve_profile`)."""

    def __post_init__(self) -> None:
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
        return f"--profile {self.base}" + "".join(
            f" --set {shlex.quote(o)}" for o in self.overrides
        )

    @property
    def latent_width(self) -> int:
        """Width of the latent Z the rollouts log: the widths of RolloutConfig.latent_layers."""
        widths = (*self.expert.hidden, self.expert.latent_dim)
        return sum(
            widths[i] for i in latent_layer_indices(self.rollouts.latent_layers, len(widths))
        )

    @property
    def matching(self) -> MatchingConfig:
        """Stage `donors`: the matching settings of the ccwnet runs."""
        train = self.ccwnet.train
        return MatchingConfig(train.caliper, train.tau, train.pool_size, self.ccwnet.donor_seed)
