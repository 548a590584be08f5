"""The teacher's and the lookahead planner's in-cone fractions over seeded 2-minute flights,
on generated lead plans and on the hand-written ones (`aircraft.hand_plans`):
`python -m aircraft.teacher_eval [--policy teacher|planner|both] [--hand-seeds K] [--workers N]
[--set FIELD=VALUE ...] [--env-set FIELD=VALUE ...]`."""

from __future__ import annotations

import argparse
import multiprocessing as mp
from dataclasses import fields, replace
from typing import Any

import numpy as np

from aircraft.hand_plans import HAND_PLANS
from aircraft.planner import Planner, PlannerConfig
from aircraft.teacher import Teacher
from aircraft.trail_env import HELD_OUT_SEED, TrailConfig, TrailEnv

POLICIES = ("teacher", "planner")


def fly(env: TrailEnv, policy: Teacher | Planner, seed: int) -> dict[str, Any]:
    """One episode under policy.act(info); its in-cone fraction (an early end counts as
    outside) and how it ended. A Planner is reset with what the env drew for the lead."""
    _, info = env.reset(seed=seed)
    if isinstance(policy, Planner):
        policy.reset(env.plan, env.lead_ic, seed)
    steps = in_cone = 0
    while True:
        _, _, terminated, truncated, info = env.step(policy.act(info))
        steps += 1
        in_cone += bool(info["in_cone"])
        if terminated or truncated:
            break
    row = {"seed": seed, "steps": steps, "in_cone": in_cone / env.config.max_steps,
           "termination": info["termination"]}  # fmt: skip
    if isinstance(policy, Planner):
        row["fallbacks"] = policy.fallbacks
    return row


def overridden(base: Any, settings: list[str], flag: str) -> Any:
    """The frozen dataclass `base` with `field=value` overrides of its numeric and boolean
    fields (values parsed as the field's type); SystemExit naming the bad one."""
    names = [f.name for f in fields(base)]
    changes: dict[str, Any] = {}
    for item in settings:
        name, sep, value = item.partition("=")
        if not sep or name not in names:
            raise SystemExit(f"{flag} {item!r}: expected field=value, fields: {', '.join(names)}")
        kind = type(getattr(base, name))
        if kind is bool:
            changes[name] = value.lower() in ("1", "true", "yes")
        elif kind in (int, float):
            changes[name] = kind(float(value))
        else:
            raise SystemExit(f"{flag} {name}: only numeric and boolean fields can be set here")
    try:
        return replace(base, **changes)
    except ValueError as err:
        raise SystemExit(f"{flag}: {err}") from None


def _fly_job(job: tuple[str, int, str, TrailConfig, PlannerConfig]) -> dict[str, Any]:
    """One flight: (policy, seed, hand-written plan name or "generated", env, planner config)."""
    name, seed, plan, config, planner = job
    policy = Planner(config, planner) if name == "planner" else Teacher(config)
    env = TrailEnv(config, lead_plan=None if plan == "generated" else HAND_PLANS[plan])
    return {"policy": name, "plan": plan, **fly(env, policy, seed)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=HELD_OUT_SEED, help="first seed")
    parser.add_argument("--policy", choices=[*POLICIES, "both"], default="both")
    parser.add_argument(
        "--hand-seeds", type=int, default=3, help="seeds (initial conditions) per hand-written plan"
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a numeric PlannerConfig field (repeatable)",
    )
    parser.add_argument("--env-set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a numeric or boolean TrailConfig field (repeatable), "
                             "e.g. chase_autothrottle=true")  # fmt: skip
    args = parser.parse_args(argv)
    planner = overridden(PlannerConfig(), args.set, "--set")
    env = overridden(TrailConfig(), args.env_set, "--env-set")
    names = POLICIES if args.policy == "both" else (args.policy,)
    plans = [("generated", args.seed + i) for i in range(args.episodes)]
    plans += [(plan, args.seed + i) for plan in HAND_PLANS for i in range(args.hand_seeds)]
    jobs = [(name, seed, plan, env, planner) for name in names for plan, seed in plans]
    if args.workers > 1:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            rows = pool.map(_fly_job, jobs, chunksize=1)
    else:
        rows = [_fly_job(job) for job in jobs]
    for r in rows:
        extra = f", {r['fallbacks']} fallbacks" if "fallbacks" in r else ""
        print(f"{r['policy']} {r['plan']} seed {r['seed']}: in cone {r['in_cone']:.3f}, "
              f"{r['steps']} steps, {r['termination']}{extra}")  # fmt: skip
    for name in names:
        for group, keep in (("generated plans", lambda r: r["plan"] == "generated"),
                            ("hand-written plans", lambda r: r["plan"] != "generated")):  # fmt: skip
            fractions = np.array([r["in_cone"] for r in rows if r["policy"] == name and keep(r)])
            if len(fractions):
                print(f"{name} in-cone fraction over {len(fractions)} flights, {group}: "
                      f"mean {fractions.mean():.3f}, min {fractions.min():.3f}, "
                      f"max {fractions.max():.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
