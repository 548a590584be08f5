"""The teacher's in-cone fraction over seeded 2-minute flights: `python -m aircraft.teacher_eval`."""

from __future__ import annotations

import argparse

import numpy as np

from aircraft.teacher import Teacher
from aircraft.trail_env import TrailConfig, TrailEnv

HELD_OUT_SEED = 10_000  # evaluation seeds start here; training never uses them


def fly(env: TrailEnv, policy, seed: int) -> dict:
    """One episode under policy(info) -> action; its in-cone fraction and how it ended."""
    _, info = env.reset(seed=seed)
    steps = in_cone = 0
    while True:
        _, _, terminated, truncated, info = env.step(policy(info))
        steps += 1
        in_cone += bool(info["in_cone"])
        if terminated or truncated:
            break
    return {
        "seed": seed,
        "steps": steps,
        "in_cone": in_cone / env.config.max_steps,
        "termination": info["termination"],
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=HELD_OUT_SEED, help="first seed")
    args = parser.parse_args(argv)
    config = TrailConfig()
    env, teacher = TrailEnv(config), Teacher(config)
    rows = [fly(env, teacher.act, args.seed + i) for i in range(args.episodes)]
    for r in rows:
        print(
            f"seed {r['seed']}: in cone {r['in_cone']:.3f}, {r['steps']} steps, {r['termination']}"
        )
    fractions = np.array([r["in_cone"] for r in rows])
    print(
        f"teacher in-cone fraction over {len(rows)} flights: mean {fractions.mean():.3f}, "
        f"min {fractions.min():.3f}, max {fractions.max():.3f}"
    )


if __name__ == "__main__":
    main()
