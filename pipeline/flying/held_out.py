"""The held-out evaluation flights: planner, teachers and expert on the same seeds and plans."""

from __future__ import annotations

from dataclasses import replace

import pandas as pd
from tqdm import tqdm

from aircraft.hand_plans import GENERATED, HAND_PLANS
from aircraft.trail_env import TrailConfig
from pipeline.config import ExpertConfig
from pipeline.flying.backbone import Backbone
from pipeline.flying.flights import Flight, FlightPool, Sortie, summary_frame
from pipeline.tables.expert import EVAL_SCHEMA

__all__ = ["POLICIES", "held_out_flights", "held_out_sorties", "paper_task"]


POLICIES = ("planner", "teacher", "paper_teacher", "expert")
"""Who flies the held-out evaluation, in the order the tables list them. `paper_teacher` is
the reactive teacher on the paper's fixed throttle (flown only when the task has the chase
autothrottle): the old baseline, on the same seeds and plans."""


def paper_task(config: TrailConfig) -> TrailConfig:
    """The task with the paper's fixed chase throttle."""
    return replace(config, chase_autothrottle=False)


def held_out_sorties(
    cfg: ExpertConfig, paper_teacher: bool = False, policies: tuple[str, ...] = POLICIES
) -> list[tuple[str, Sortie]]:
    """Every held-out flight as (policy, sortie): generated plans on the held-out seeds, then
    each hand-written plan from hand_plan_seeds initial conditions, for each of `policies`
    (`paper_teacher` only when asked: when the task's throttle is not the paper's). The
    expert's sorties have no backbone yet: the caller gives it."""
    plans = [(GENERATED, cfg.held_out_seed + i) for i in range(cfg.eval_episodes)]
    plans += [(p, cfg.held_out_seed + i) for p in HAND_PLANS for i in range(cfg.hand_plan_seeds)]
    names = [n for n in policies if paper_teacher or n != "paper_teacher"]
    return [
        (name, Sortie(seed=seed, plan=plan, coach="planner" if name == "planner" else "teacher"))
        for name in names
        for plan, seed in plans
    ]


def held_out_flights(
    pool: FlightPool, backbone: Backbone, cfg: ExpertConfig, paper_pool: FlightPool | None = None
) -> pd.DataFrame:
    """Planner, teacher and expert on the same held-out flights: one row per policy and flight;
    with `paper_pool` (a pool on paper_task) the paper's teacher too."""
    jobs = held_out_sorties(cfg, paper_teacher=paper_pool is not None)
    sorties = [s if name != "expert" else replace(s, backbone=backbone) for name, s in jobs]
    ours = [s for (name, _), s in zip(jobs, sorties, strict=True) if name != "paper_teacher"]
    theirs = [s for (name, _), s in zip(jobs, sorties, strict=True) if name == "paper_teacher"]
    bar = tqdm(total=len(sorties), desc="expert: held-out flights", unit="flight")
    flights: dict[str, list[Flight]] = {"ours": [], "theirs": []}
    for key, flown in (
        ("ours", pool.map(ours)),
        ("theirs", paper_pool.map(theirs) if theirs else iter(())),
    ):
        for flight in flown:
            flights[key].append(flight)
            bar.update()
    bar.close()
    it = {key: iter(f) for key, f in flights.items()}
    ordered = [next(it["theirs" if name == "paper_teacher" else "ours"]) for name, _ in jobs]
    df = summary_frame(ordered).drop(columns="episode")
    return df.assign(policy=[name for name, _ in jobs])[EVAL_SCHEMA.names]
