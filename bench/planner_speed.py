"""Decisions per second of the lookahead planner against the reactive teacher, on the same
states of one flight, in one process (the teacher is the baseline of the ratio).

The planner's cost per decision grows with its horizon (steps flown per candidate) more than
with its sample count (numpy vectorises over the candidates), so both are swept.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

from aircraft.planner import Planner, PlannerConfig
from aircraft.teacher import Teacher
from aircraft.trail_env import TrailConfig, TrailEnv


def _states(config: TrailConfig, seed: int, steps: int) -> tuple[TrailEnv, list[dict]]:
    env, teacher = TrailEnv(config), Teacher(config)
    _, info = env.reset(seed=seed)
    states = [info]
    for _ in range(steps - 1):
        _, _, terminated, truncated, info = env.step(teacher.act(info))
        states.append(info)
        if terminated or truncated:
            break
    return env, states


def _rate(act, states: list[dict], repeats: int = 1) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        for info in states:
            act(info)
    return repeats * len(states) / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--decisions", type=int, default=100)
    args = parser.parse_args(argv)
    config = TrailConfig()
    env, states = _states(config, 10_000, args.decisions)
    teacher = _rate(Teacher(config).act, states, repeats=10)
    print(f"planner bench ({len(states)} states of held-out flight 10000, one core):")
    print(f"  teacher: {teacher:.0f} decisions/s (baseline)")
    base = PlannerConfig()
    for horizon, samples in (
        (base.horizon_s, base.samples),
        (base.horizon_s, 2 * base.samples),
        (base.horizon_s / 2, base.samples),
    ):
        planner = Planner(config, replace(base, horizon_s=horizon, samples=samples))
        planner.reset(env.plan, env.lead_ic, 10_000)
        planner.act(states[0])  # load the compiled kernels (numba's cache) outside the timing
        planner.reset(env.plan, env.lead_ic, 10_000)
        rate = _rate(planner.act, states)
        print(
            f"  planner, {horizon:g} s horizon, {samples} samples: {rate:.1f} decisions/s "
            f"({teacher / rate:.0f}x the teacher's time; a 2-minute flight "
            f"{config.max_steps / rate:.0f} s of one core)"
        )


if __name__ == "__main__":
    main()
