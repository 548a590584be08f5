"""The teacher's and the lookahead planner's in-cone fractions over seeded 2-minute flights:
`python -m aircraft.teacher_eval [--policy teacher|planner|both] [--workers N]`."""

from __future__ import annotations

import argparse
import multiprocessing as mp
from typing import Any

import numpy as np

from aircraft.planner import Planner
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


def _fly_job(job: tuple[str, int]) -> dict[str, Any]:
    name, seed = job
    config = TrailConfig()
    policy = Planner(config) if name == "planner" else Teacher(config)
    return {"policy": name, **fly(TrailEnv(config), policy, seed)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=HELD_OUT_SEED, help="first seed")
    parser.add_argument("--policy", choices=[*POLICIES, "both"], default="both")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    names = POLICIES if args.policy == "both" else (args.policy,)
    jobs = [(name, args.seed + i) for name in names for i in range(args.episodes)]
    if args.workers > 1:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            rows = pool.map(_fly_job, jobs, chunksize=1)
    else:
        rows = [_fly_job(job) for job in jobs]
    for r in rows:
        extra = f", {r['fallbacks']} fallbacks" if "fallbacks" in r else ""
        print(f"{r['policy']} seed {r['seed']}: in cone {r['in_cone']:.3f}, {r['steps']} steps, "
              f"{r['termination']}{extra}")  # fmt: skip
    for name in names:
        fractions = np.array([r["in_cone"] for r in rows if r["policy"] == name])
        print(f"{name} in-cone fraction over {len(fractions)} flights: mean {fractions.mean():.3f}, "
              f"min {fractions.min():.3f}, max {fractions.max():.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
