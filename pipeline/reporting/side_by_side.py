"""The held-out flights as text: each policy per flight, means with intervals, paired differences."""

from __future__ import annotations

import pandas as pd

from aircraft.hand_plans import GENERATED, HAND_PLANS
from aircraft.trail_env import TIME_LIMIT
from pipeline.flying.held_out import POLICIES
from pipeline.reporting.stats import mean_ci, paired
from pipeline.tables.expert import EXPERT_BASELINES

__all__ = ["side_by_side"]


def side_by_side(evaluation: pd.DataFrame) -> str:
    """Planner, teachers and expert per held-out flight, their means with 95% intervals, and
    the expert's paired difference to each teacher, as text."""
    present = [p for p in POLICIES if p in set(evaluation["policy"])]
    table = evaluation.pivot(index=["plan", "seed"], columns="policy", values="in_cone")[present]
    order = {plan: i for i, plan in enumerate((GENERATED, *HAND_PLANS))}
    table = table.sort_index(key=lambda idx: idx.map(order) if idx.name == "plan" else idx)
    ends = evaluation.pivot(index=["plan", "seed"], columns="policy", values="termination")
    lines = ["  plan                            seed  " + "  ".join(f"{p:>7}" for p in present)]
    for (plan, seed), row in table.iterrows():
        early = [
            f"{p}: {ends.loc[(plan, seed), p]}"
            for p in present
            if ends.loc[(plan, seed), p] != TIME_LIMIT
        ]
        note = f"  ({', '.join(early)})" if early else ""
        lines.append(
            f"  {plan:<30}  {seed}  " + "  ".join(f"{row[p]:7.3f}" for p in present) + note
        )
    for group, keep in (
        ("held-out seeds", table.index.get_level_values("plan") == GENERATED),
        ("hand-written plans", table.index.get_level_values("plan") != GENERATED),
    ):
        part = table[keep]
        if part.empty:
            continue
        lines.append(f"{group}, in-cone fraction over {len(part)} flights:")
        for name in present:
            est, early = mean_ci(part[name]), int((ends[keep][name] != TIME_LIMIT).sum())
            lines.append(
                f"  {name:>7}: mean {est.mean:.3f} [95% CI {est.low:.3f}, {est.high:.3f}], "
                f"min {part[name].min():.3f}, early ends {early}"
            )
        for base in (b for b in EXPERT_BASELINES if {"expert", b} <= set(present)):
            d = paired(part["expert"], part[base])
            test = f"paired t-test p = {d.p:.2g}" if d.tested else "too few pairs for a test"
            lines.append(
                f"  expert - {base}: {d.mean:+.3f} [95% CI {d.low:+.3f}, {d.high:+.3f}], {test}"
            )
    planner = evaluation[evaluation["policy"] == "planner"]
    if len(planner):
        lines.append(
            f"planner fallbacks to the teacher: {int(planner['fallbacks'].sum())} "
            f"decisions in {len(planner)} flights"
        )
    return "\n".join(lines)
