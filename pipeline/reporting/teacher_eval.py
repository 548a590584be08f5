"""`make teacher-eval`: the reactive teacher's and the lookahead planner's in-cone fractions on
the held-out flights (generated lead plans, then the hand-written ones), side by side.

`python -m pipeline.reporting.teacher_eval [--policy teacher|planner|both] [--episodes N]
[--hand-seeds K] [--workers N] [--set FIELD=VALUE ...] [--env-set FIELD=VALUE ...]`: the same
sorties and flight loop as the expert stage's held-out evaluation, without the expert.
"""

from __future__ import annotations

import argparse

from aircraft.planner import PlannerConfig
from aircraft.trail_env import HELD_OUT_SEED, TrailConfig
from pipeline.config import ExpertConfig
from pipeline.flying.flights import FlightPool, summary_frame
from pipeline.flying.held_out import held_out_sorties
from pipeline.overrides import override
from pipeline.reporting.side_by_side import side_by_side

__all__ = ["COACH_POLICIES", "main"]

COACH_POLICIES = ("planner", "teacher")


def _settings(base, items: list[str], flag: str):
    try:
        return override(base, items)
    except ValueError as err:
        raise SystemExit(f"{flag}: {err}") from None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m pipeline.reporting.teacher_eval", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--episodes", type=int, default=20, help="held-out seeds, generated plans")
    parser.add_argument("--seed", type=int, default=HELD_OUT_SEED, help="first seed")
    parser.add_argument("--policy", choices=[*COACH_POLICIES, "both"], default="both")
    parser.add_argument(
        "--hand-seeds", type=int, default=3, help="seeds (initial conditions) per hand-written plan"
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a PlannerConfig field (repeatable)",
    )
    parser.add_argument(
        "--env-set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a TrailConfig field (repeatable), e.g. chase_autothrottle=false",
    )
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.hand_seeds < 0 or args.workers < 1:
        parser.error("--episodes and --workers must be >= 1, --hand-seeds >= 0")
    planner = _settings(PlannerConfig(), args.set, "--set")
    env = _settings(TrailConfig(), args.env_set, "--env-set")
    cfg = ExpertConfig(
        held_out_seed=args.seed, eval_episodes=args.episodes, hand_plan_seeds=args.hand_seeds
    )
    names = COACH_POLICIES if args.policy == "both" else (args.policy,)
    jobs = held_out_sorties(cfg, policies=names)
    with FlightPool(env, args.workers, planner if "planner" in names else None) as pool:
        flights = list(pool.map(s for _, s in jobs))
    evaluation = summary_frame(flights).assign(policy=[name for name, _ in jobs])
    print(side_by_side(evaluation))


if __name__ == "__main__":
    main()
