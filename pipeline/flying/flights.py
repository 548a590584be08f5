"""Seeded episodes flown in worker processes: the one loop that DAgger, evaluation and rollouts share.

A `Sortie` says who flies (the teacher, the expert's backbone, or a per-step mix of the two) and
what to record; `fly` flies it in an env and returns a `Flight`: a per-step trace and a summary.
`FlightPool` flies many sorties across processes and yields their flights in sortie order, so the
result never depends on the number of workers.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np
import pandas as pd

from aircraft.geometry import aspect_overshoot_deg, range_overshoot_ft
from aircraft.hand_plans import GENERATED, HAND_PLANS
from aircraft.planner import COACHES, Planner, PlannerConfig
from aircraft.teacher import Teacher
from aircraft.trail_env import (
    ACTION_NAMES,
    OBSERVATION_NAMES,
    SAFETY_NAMES,
    STATE_NAMES,
    TrailConfig,
    TrailEnv,
)
from pipeline.infra.parallel import WorkerPool

__all__ = [
    "COACHES",
    "UNTIL",
    "Coach",
    "Flight",
    "FlightPool",
    "Pilot",
    "Sortie",
    "episode_frame",
    "fly",
    "summary_frame",
]

UNTIL = "until"
"""The end of a flight that its sortie's `until_s` cut short."""


class Coach(Protocol):
    """A privileged policy over the env's info: the Teacher or the Planner."""

    def reset(self, plan: Any, lead_ic: Any, seed: int = 0) -> None: ...
    def act(self, info: dict[str, Any]) -> np.ndarray: ...


class Pilot(Protocol):
    """What can fly a sortie: the expert's Backbone, or a CCW-Net wrapped around it.

    A pilot that steers by the step itself (a what-if flight, `pipeline.flying.whatif`) also has
    `head_at(z, obs, info)`, which `fly` then asks instead of `head`.
    """

    def latent(self, x: np.ndarray) -> np.ndarray: ...
    def head(self, z: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Sortie:
    """One episode to fly."""

    seed: int
    """Seed of env.reset (lead plan and initial conditions) and of the sortie's own noise."""
    backbone: Pilot | None = None
    """The policy flying (latent, then head); None = the coach flies."""
    beta: float = 0.0
    """Probability per step that the coach flies instead of the backbone (DAgger)."""
    noise: float = 0.0
    """Std of Gaussian noise added to the flown action (clipped to [-1, 1])."""
    label: bool = False
    """Record the coach's action at every visited state (the trace's `coach`)."""
    episode: int = 0
    """The episode's index in its dataset (carried through to the trace)."""
    coach: str = "teacher"
    """Who flies when the backbone does not and labels states: one of COACHES."""
    plan: str = GENERATED
    """The lead's plan: drawn from the seed (GENERATED) or a HAND_PLANS name."""
    prefix: np.ndarray | None = field(default=None, compare=False)
    """(K, 2) actions flown open-loop for the first K steps, unrecorded: the replay of a
    recorded flight up to a what-if's start (the env is deterministic, so it lands on the
    recorded state). The trace and summary then start at step K."""
    until_s: float | None = None
    """End the flight (truncated) once the time since reset reaches this: what-if windows."""

    def __post_init__(self) -> None:
        if self.coach not in COACHES:
            raise ValueError(f"Sortie.coach must be one of {COACHES}, got {self.coach!r}")
        if self.plan != GENERATED and self.plan not in HAND_PLANS:
            raise ValueError(
                f"Sortie.plan must be {GENERATED!r} or one of {sorted(HAND_PLANS)}, "
                f"got {self.plan!r}"
            )


class Flight(NamedTuple):
    """What one sortie produced."""

    summary: dict[str, Any]
    """seed, episode, plan, fallbacks (the planner's decisions that fell back to the teacher),
    steps, in_cone, time_outside_s, worst_range_ft, worst_aspect_deg,
    safety_violations, return, termination."""
    trace: dict[str, np.ndarray]
    """Per step t (the state the action was chosen in): obs, z, y (the expert's action, NaN
    when the coach flies alone), flown, coach (the coach's action; NaN where it was not asked), t_s, range_ft,
    aspect_deg, in_cone, safety, lead, chase (STATE_NAMES), lead_geodetic, chase_geodetic
    (GEODETIC_NAMES); and of the step's transition: reward, terminated, truncated."""


def fly(env: TrailEnv, coach: Coach, sortie: Sortie) -> Flight:
    """Fly one sortie to its end (termination or the time limit); `coach` is the sortie's
    coach. Where the coach is asked at all it is asked at every step, so that a planner's
    warm start follows the flight; where it is never asked it is not reset either."""
    rng = np.random.default_rng((sortie.seed, 0x5EED))
    options = None if sortie.plan == GENERATED else {"lead_plan": HAND_PLANS[sortie.plan]}
    obs, info = env.reset(seed=sortie.seed, options=options)
    cfg, bb = env.config, sortie.backbone
    coached = bb is None or sortie.beta > 0.0 or sortie.label
    if coached:  # a planner's reset flies the lead ahead: only when it will be asked
        coach.reset(env.plan, env.lead_ic, sortie.seed)
    rows: dict[str, list] = {k: [] for k in _STEP_KEYS}
    nan2 = np.full(2, np.nan, np.float32)
    ret, terminated, truncated = 0.0, False, False
    for action in () if sortie.prefix is None else sortie.prefix:
        obs, _, terminated, truncated, info = env.step(np.asarray(action, np.float32))
        if terminated or truncated:
            raise ValueError(
                f"the prefix of sortie {sortie.seed} ends its flight "
                f"({info['termination']}): nothing is left to fly"
            )
    until = np.inf if sortie.until_s is None else sortie.until_s
    while not (terminated or truncated):
        use_coach = bb is None or (sortie.beta > 0.0 and rng.random() < sortie.beta)
        coached_action = coach.act(info) if (use_coach or sortie.label) else nan2
        z = None if bb is None else bb.latent(obs[None])[0]
        y = nan2 if z is None else _head(bb, z, obs, info)
        flown = coached_action if use_coach else y
        if sortie.noise > 0.0:
            flown = np.clip(flown + rng.normal(0.0, sortie.noise, 2), -1.0, 1.0)
        flown = np.asarray(flown, np.float32)
        _append(rows, obs, z, y, flown, coached_action, info)
        obs, reward, terminated, truncated, next_info = env.step(flown)
        rows["reward"].append(reward)
        rows["terminated"].append(terminated)
        truncated = truncated or next_info["t_s"] >= until - 1e-9
        rows["truncated"].append(truncated)
        ret += reward
        info = next_info
    trace = {k: np.asarray(v) for k, v in rows.items() if v and v[0] is not None}
    summary = _summary(sortie, cfg, trace, ret, info.get("termination", UNTIL))
    summary["fallbacks"] = int(getattr(coach, "fallbacks", 0)) if coached else 0
    return Flight(summary, trace)


_STEP_KEYS = (
    "obs",
    "z",
    "y",
    "flown",
    "coach",
    "t_s",
    "range_ft",
    "aspect_deg",
    "in_cone",
    "safety",
    "lead",
    "chase",
    "lead_geodetic",
    "chase_geodetic",
    "reward",
    "terminated",
    "truncated",
)


def _head(pilot: Pilot, z: np.ndarray, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
    at = getattr(pilot, "head_at", None)
    return pilot.head(z[None])[0] if at is None else at(z, obs, info)


def _append(rows: dict[str, list], obs, z, y, flown, coached, info) -> None:
    for key, value in (
        ("obs", obs),
        ("z", z),
        ("y", y),
        ("flown", flown),
        ("coach", coached),
        ("t_s", info["t_s"]),
        ("range_ft", info["range_ft"]),
        ("aspect_deg", info["aspect_deg"]),
        ("in_cone", info["in_cone"]),
        ("safety", info["safety"]),
        ("lead", info["lead"]),
        ("chase", info["chase"]),
        ("lead_geodetic", info["lead_geodetic"]),
        ("chase_geodetic", info["chase_geodetic"]),
    ):
        rows[key].append(value)


def _summary(
    sortie: Sortie, cfg: TrailConfig, trace: dict[str, np.ndarray], ret: float, end: str
) -> dict[str, Any]:
    steps = len(trace["reward"])
    in_cone = int(trace["in_cone"].sum())
    # Steps lost to an early termination count as outside: the fraction is over the full flight
    # (of the part a prefix or until_s leaves to fly).
    start = 0 if sortie.prefix is None else len(sortie.prefix)
    stop = (
        cfg.max_steps
        if sortie.until_s is None
        else min(cfg.max_steps, round(sortie.until_s * cfg.agent_hz))
    )
    planned = max(1, stop - start)
    return {
        "seed": sortie.seed,
        "episode": sortie.episode,
        "plan": sortie.plan,
        "steps": steps,
        "in_cone": in_cone / planned,
        "time_outside_s": (planned - in_cone) / cfg.agent_hz,
        "worst_range_ft": float(max(0.0, range_overshoot_ft(trace["range_ft"], cfg.cone).max())),
        "worst_aspect_deg": float(
            max(0.0, aspect_overshoot_deg(trace["aspect_deg"], cfg.cone).max())
        ),
        "safety_violations": int((trace["safety"] > 0.0).any(axis=1).sum()),
        "return": float(ret),
        "termination": end,
    }


def summary_frame(flights: Iterable[Flight]):
    """The flights' summaries as a DataFrame, one row per flight."""
    import pandas as pd

    return pd.DataFrame([f.summary for f in flights])


# ------------------------------------------------------------------ workers
def _flight_kit(
    config: TrailConfig, planner: PlannerConfig | None
) -> tuple[TrailEnv, dict[str, Coach]]:
    """What a worker builds once: one env, the teacher and (when configured) the planner."""
    coaches: dict[str, Coach] = {"teacher": Teacher(config)}
    if planner is not None:
        coaches["planner"] = Planner(config, planner)
    return TrailEnv(config), coaches


def _fly_with(kit: tuple[TrailEnv, dict[str, Coach]], sortie: Sortie) -> Flight:
    env, coaches = kit
    if sortie.coach not in coaches:
        raise ValueError(f"this FlightPool has no {sortie.coach}: pass its config to FlightPool")
    return fly(env, coaches[sortie.coach], sortie)


class FlightPool:
    """Processes that each hold one env, the teacher and optionally the planner, built once;
    `map` keeps sortie order.

    With one worker everything runs in this process (no pickling), with identical results.
    """

    def __init__(
        self, config: TrailConfig, workers: int, planner: PlannerConfig | None = None
    ) -> None:
        self.config, self.workers = config, workers
        self._pool = WorkerPool(workers, _flight_kit, (config, planner))

    def map(self, sorties: Iterable[Sortie]) -> Iterator[Flight]:
        """Fly the sorties; their flights in the same order."""
        return self._pool.imap(_fly_with, sorties)

    def close(self, graceful: bool = True) -> None:
        self._pool.close(graceful)

    def __enter__(self) -> FlightPool:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(graceful=exc_type is None)


def episode_frame(flight: Flight) -> pd.DataFrame:
    """One flight's trace as rollout rows."""
    tr, steps = flight.trace, flight.summary["steps"]
    cols: dict[str, np.ndarray] = {
        "episode": np.full(steps, flight.summary["episode"], np.int64),
        "seed": np.full(steps, flight.summary["seed"], np.int64),
        "step": np.arange(steps, dtype=np.int64),
        "t_s": tr["t_s"].astype(np.float64),
    }
    for block, names, key in (
        ("x", OBSERVATION_NAMES, "obs"),
        ("y", ACTION_NAMES, "y"),
        ("a", ACTION_NAMES, "flown"),
        ("lead", STATE_NAMES, "lead"),
        ("chase", STATE_NAMES, "chase"),
        ("safety", SAFETY_NAMES, "safety"),
    ):
        cols.update({f"{block}_{n}": tr[key][:, i] for i, n in enumerate(names)})
    cols.update({f"z_{i}": tr["z"][:, i] for i in range(tr["z"].shape[1])})
    cols.update(
        range_ft=tr["range_ft"],
        aspect_deg=tr["aspect_deg"],
        in_cone=tr["in_cone"].astype(bool),
        reward=tr["reward"].astype(np.float64),
        terminated=tr["terminated"].astype(bool),
        truncated=tr["truncated"].astype(bool),
    )
    ending = np.full(steps, "", dtype=object)
    ending[-1] = flight.summary["termination"]
    cols["termination"] = ending
    return pd.DataFrame(cols)
