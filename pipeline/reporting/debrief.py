"""The debrief's words: a summary a pilot reads first, then the flight's events (label flicker
merged, the end told) with the chase's state and each concept's push in g and deg/s, and what
each what-if changed, in markdown.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pandas as pd

from aircraft.geometry import Cone
from aircraft.trail_env import ACTION_NAMES, TrailConfig
from pipeline.concepts import LABELLED_COLUMNS, SPEC, TREATMENT_COLUMNS, joint_name
from pipeline.flying.concept_truth import ExpertAnswers
from pipeline.flying.expert_effects import cosines
from pipeline.flying.whatif import WhatIf
from pipeline.reporting.pilot import Stick, excursions, figure, plan_lines, runs, state_words
from pipeline.tables.shared import RunKey

__all__ = [
    "active_names",
    "debrief_markdown",
    "events",
    "joint_names",
    "label_events",
    "moments",
    "narrate",
    "summary_lines",
    "whatif_changes",
]

_UNDECIDED = 0.05
"""|score| below which the wrapper is told as undecided between a pair's concepts."""
_LISTED = 5
"""Excursions listed one by one in the summary."""


def _why_no_estimate(row: pd.Series) -> str:
    """Why a step's active concept has no interventional estimate."""
    unlabelled = [
        SPEC.pair_names[p].replace("_", "/")
        for p, c in enumerate(LABELLED_COLUMNS)
        if c in row.index and not row[c]
    ]
    if unlabelled:
        return (
            f"{' and '.join(unlabelled)} is unlabelled here, level flight inside the deadband, "
            f"and the data's effects are estimated on fully labelled steps only"
        )
    return "no matched donors within the caliper at this state"


def _agreement(row: pd.Series, name: str) -> str:
    cos = row[f"cos_{name}"]
    if math.isnan(cos):
        return f"no interventional estimate: {_why_no_estimate(row)}"
    word = "agrees" if cos >= 0.5 else "partly agrees" if cos > 0.0 else "disagrees"
    return f"the data's interventional effect {word} (cos {cos:+.2f})"


def active_names(row: pd.Series) -> list[str]:
    """The concepts the geometry labels active at a step, pair by pair."""
    return [SPEC.names[2 * p + (0 if row[c] else 1)] for p, c in enumerate(TREATMENT_COLUMNS)]


def _expert_words(i: int, name: str, da: np.ndarray, answers: ExpertAnswers | None) -> str:
    """Whether the frozen expert's own counterfactual at step i agrees with the concept's push."""
    if answers is None:
        return ""
    truth, skipped = answers(i, SPEC.names.index(name) // 2)
    if truth is None:
        return f"; no counterfactual of the expert's here ({skipped.replace('_', ' ')})"
    cos = float(cosines(da[None], truth[None])[0])
    if math.isnan(cos):
        return "; the expert's own counterfactual barely moves its stick"
    word = "agrees" if cos >= 0.5 else "partly agrees" if cos > 0.0 else "disagrees"
    return f"; the expert's own counterfactual {word} (cos {cos:+.2f})"


def _concept_line(
    row: pd.Series, name: str, stick: Stick, i: int = 0, answers: ExpertAnswers | None = None
) -> str:
    pair = SPEC.pair_names[SPEC.names.index(name) // 2]
    score = row[f"score_{pair}"]
    first, second = pair.split("_")
    if abs(score) < _UNDECIDED:
        held = f"the wrapper is undecided between {first} and {second}, score {score:+.2f}"
    else:
        believes = first if score > 0 else second
        held = f"the wrapper {'holds it too' if believes == name else 'reads ' + believes}, score {score:+.1f}"
    da = np.array([row[f"da_{name}_{a}"] for a in ACTION_NAMES])
    push = stick.push(da)
    does = f"asks {push} per step" if push else "barely moves the stick"
    return (
        f"**{name}** ({held}): {does}; {_agreement(row, name)}{_expert_words(i, name, da, answers)}"
    )


def joint_names(steps: pd.DataFrame) -> list[str]:
    """Each step's joint concept label, e.g. Lag-Dive."""
    return [
        joint_name(bool(a), bool(b))
        for a, b in zip(steps["concept_lead"], steps["concept_climb"], strict=True)
    ]


def moments(steps: pd.DataFrame) -> list[tuple[int, str]]:
    """(row index, what happened) at each change of the active concepts and each exit from or
    return to the cone, in time order; the first step opens the flight. Every change: the
    replay's messages (the debrief's events merge flicker, see `events`)."""
    joint = joint_names(steps)
    cone = steps["in_cone"].to_numpy()
    out = [(0, f"Start: {joint[0]}, {'inside' if cone[0] else 'outside'} the cone")]
    for i in range(1, len(steps)):
        if joint[i] != joint[i - 1]:
            out.append((i, f"{joint[i - 1]} → {joint[i]}"))
        if cone[i] != cone[i - 1]:
            out.append(
                (i, "back inside the cone" if cone[i] else "cone violation: leaves the cone")
            )
    return out


def label_events(labels: list[str], hz: int, hold_s: float) -> list[tuple[int, str]]:
    """(row index, what) at each change between labels held at least hold_s; the shorter runs
    between two held ones are told as one flicker, not one event each."""
    spans = [(first, end, labels[first]) for first, end in runs(labels)]
    if not spans:
        return []
    held = [k for k, (first, end, _) in enumerate(spans) if k == 0 or (end - first) / hz >= hold_s]
    out: list[tuple[int, str]] = []

    def brief(between: list[tuple[int, int, str]]) -> str:
        names = sorted({r[2] for r in between})
        return (
            f"{len(between)} brief change{'s' * (len(between) != 1)} through "
            f"{', '.join(names)} from {between[0][0] / hz:.1f} to {between[-1][1] / hz:.1f} s"
        )

    for i, j in itertools.pairwise(held):
        (_, _, before), between, (start, _, now) = spans[i], spans[i + 1 : j], spans[j]
        if now == before:
            out.append((between[0][0], f"{before} flickers: {brief(between)}, then {now} again"))
        elif between:
            out.append((start, f"{before} → {now}, after {brief(between)}"))
        else:
            out.append((start, f"{before} → {now}"))
    if tail := spans[held[-1] + 1 :]:
        out.append((tail[0][0], f"{spans[held[-1]][2]} flickers to the end: {brief(tail)}"))
    return out


def events(steps: pd.DataFrame, cone: Cone, hz: int, hold_s: float) -> list[tuple[int, str]]:
    """The debrief's events in time order: the start, the held label changes (flicker
    merged), each exit from the cone (with its side) and each return."""
    joint = joint_names(steps)
    first = f"Start: {joint[0]}, {'inside' if steps['in_cone'].iloc[0] else 'outside'} the cone"
    out = [(0, first), *label_events(joint, hz, hold_s)]
    for ex in excursions(steps, cone):
        if ex.first > 0:
            out.append((ex.first, f"leaves the cone: {ex.why}"))
        if ex.back:
            out.append(
                (ex.last + 1, f"back inside the cone after {(ex.last + 1 - ex.first) / hz:.1f} s")
            )
    return sorted(out, key=lambda e: e[0])


def narrate(
    steps: pd.DataFrame,
    states: pd.DataFrame,
    env: TrailConfig,
    hold_s: float,
    end: str,
    answers: ExpertAnswers | None = None,
) -> list[str]:
    """The flight in a pilot's words, one Markdown item per event (see `events`), the end last;
    with `answers`, each concept's push beside the expert's own counterfactual there."""
    stick, lines, last = Stick.of(env), [], -1
    for i, what in events(steps, env.cone, env.agent_hz, hold_s):
        row = steps.iloc[i]
        lines.append(f"- **t = {row['t_s']:.1f} s**, {what}: {state_words(states.iloc[i], row)}.")
        if i != last:  # a second event at the same step: its concepts are already told
            lines += [f"  - {_concept_line(row, n, stick, i, answers)}" for n in active_names(row)]
        last = i
    lines.append(f"- **t = {steps['t_s'].iloc[-1]:.1f} s**, the end: {end}")
    final = len(steps) - 1
    lines += [
        f"  - {_concept_line(steps.iloc[final], n, stick, final, answers)}"
        for n in active_names(steps.iloc[final])
    ]
    return lines


def _leaning(steps: pd.DataFrame, stick: Stick) -> str:
    """The concept the wrapper pushed hardest with while active, and whether the data agree."""
    best, best_push = None, -1.0
    for p, col in enumerate(TREATMENT_COLUMNS):
        for k, name in enumerate(SPEC.names[2 * p : 2 * p + 2]):
            mine = steps[steps[col] == (k == 0)]
            if mine.empty:
                continue
            da = mine[[f"da_{name}_{a}" for a in ACTION_NAMES]].to_numpy(np.float64)
            push = float(np.linalg.norm(da, axis=1).sum())  # its push over the whole flight
            if push > best_push:
                best, best_push = (name, mine, da), push
    if best is None:
        return "The wrapper's concepts: no step to read them on."
    name, mine, da = best
    mean = np.abs(da).mean(axis=0)
    cos = mine[f"cos_{name}"].to_numpy(np.float64)
    known = cos[~np.isnan(cos)]
    share = f"{len(mine) / len(steps):.0%} of the steps"
    if len(known) == 0:
        data = f"no interventional estimate on any of its steps: {_why_no_estimate(mine.iloc[0])}"
    else:
        data = (
            f"the data agree (cos ≥ 0.5) on {np.mean(known >= 0.5):.0%} of its {len(known)} "
            f"steps with an estimate (mean cos {known.mean():+.2f})"
        )
        if len(known) < len(mine):
            why = _why_no_estimate(mine[np.isnan(cos)].iloc[0])
            data += f"; {len(mine) - len(known)} steps have none ({why})"
    g, rate = figure(mean[0] * stick.g_per_unit), figure(mean[1] * stick.deg_s_per_unit, 1)
    return (
        f"The wrapper leaned most on **{name}** (active {share}): on average it asks {g} g of "
        f"pitch and {rate}°/s of roll per step; {data}."
    )


def summary_lines(
    steps: pd.DataFrame, states: pd.DataFrame, env: TrailConfig, plan, end: str
) -> list[str]:
    """The debrief's summary: the lead's maneuvers, how well the chase held the cone, where and
    why it left it, how the flight ended, and the concept the wrapper leaned on."""
    hz, inside = env.agent_hz, steps["in_cone"].to_numpy(bool)
    flown_s = len(steps) / hz
    out = [
        "- **The lead** flew: " + "; ".join(plan_lines(plan, flown_s)) + "."
        if plan
        else "- **The lead**: its plan is not recorded."
    ]
    found = excursions(steps, env.cone)
    held = (
        f"- **The chase** held the cone {inside.mean():.1%} of the {flown_s:.1f} s flown "
        f"({inside.sum() / hz:.1f} s inside)"
    )
    if not found:
        out.append(held + ", never leaving it.")
    else:
        out.append(
            held + f"; it left it {len(found)} time{'s' * (len(found) != 1)}, "
            f"{(~inside).sum() / hz:.1f} s outside in all:"
        )
        for ex in found[:_LISTED]:
            t0, dur = ex.first / hz, (ex.last + 1 - ex.first) / hz
            lead = _maneuver_at(plan, t0)
            stay = f"for {dur:.1f} s" if ex.back else "and never came back"
            worst = "" if ex.worst == ex.why else f", at worst it {ex.worst}"
            out.append(
                f"  - at {t0:.1f} s {stay}: it {ex.why}{worst}"
                + (f", while the lead flew {lead}" if lead else "")
                + f" ({joint_names(steps.iloc[[ex.first]])[0]} at the exit)."
            )
        if len(found) > _LISTED:
            out.append(f"  - and {len(found) - _LISTED} more (see the events).")
    out += [f"- **The end.** {end}", "- " + _leaning(steps, Stick.of(env))]
    return out


def _maneuver_at(plan, t_s: float) -> str:
    t = 0.0
    for seg in plan or ():
        if t <= t_s < t + seg.duration_s:
            return plan_lines([seg], seg.duration_s)[0].split(": ", 1)[1]
        t += seg.duration_s
    return ""


def whatif_changes(
    factual: pd.DataFrame, whatif: WhatIf, f: pd.DataFrame, swapped: tuple[int, int], hz: int
) -> list[str]:
    last = min(len(factual), len(f)) - 1  # the what-if's flight may end before the flown one
    k0, k1 = min(round(whatif.start_s * hz), last), min(round(whatif.end_s * hz), last)
    win = slice(k0, k1)

    def cells(g: pd.DataFrame) -> list[str]:
        return [
            f"{g['in_cone'].mean():.1%}",
            f"{g['in_cone'].iloc[win].mean():.1%}",
            f"{g['range_ft'].iloc[k1]:.0f}",
            f"{g['aspect_deg'].iloc[k1]:.1f}",
            f"{-(g['chase_pos_d'].iloc[k1] - g['chase_pos_d'].iloc[k0]):+.0f}",
        ]

    note = f"{swapped[0]} steps swapped, {swapped[1]} of them already {whatif.concept}"
    if swapped[1] == swapped[0]:
        note += ": the flight flew it anyway, so the swap only redraws it"
    return [
        f"| {whatif.label} | as flown | " + " | ".join(cells(factual)) + " | |",
        f"| {whatif.label} | what-if | " + " | ".join(cells(f)) + f" | {note} |",
    ]


def debrief_markdown(
    key: RunKey,
    seed: int,
    steps: pd.DataFrame,
    states: pd.DataFrame,
    plan,
    env: TrailConfig,
    hold_s: float,
    end: str,
    table: list[str],
    clipped: list[str],
    answers: ExpertAnswers | None = None,
) -> str:
    """The whole debrief of one flight: summary, events (with `answers`, each beside the
    expert's own counterfactual), what-ifs."""
    parts = [
        f"# Debrief: {key.name}, held-out flight {seed}",
        "",
        "## Summary",
        "",
        *summary_lines(steps, states, env, plan, end),
        "",
        "![track](track.png)",
        "",
        "![timeline](timeline.png)",
        "",
        "## The flight",
        "",
        f"Active concepts are the geometry's labels; label changes that do not hold {hold_s:g} s "
        f"are told as one flicker. The wrapper's score is > 0 for a pair's first concept. A "
        f"concept's push is its local effect on the stick: the change it asks, per "
        f"{1 / env.agent_hz:g} s step, of the load-factor command (g; pull > 0) and the roll-rate "
        f"command (°/s); the interventional effect is what the data say the concept does, and "
        f"the expert's own counterfactual what the frozen expert does when the pair is flipped "
        f"at that step (its velocity and attitude turned until the geometry's label changes: "
        f'docs/definitions.md, "Concept counterfactuals"). The replay is `flight.acmi` '
        f"(Tacview), with every label change marked.",
        "",
        *narrate(steps, states, env, hold_s, end, answers),
        "",
    ]
    if table:
        parts += [
            "## What if",
            "",
            "Each what-if flies the same seed from the same state; inside its window the pair's "
            "concept vectors are swapped for matched donors' of the named concept (rematched "
            "every step). Range, aspect and the height change (over the window) are read at "
            "the window's end.",
            "",
            "| what-if | flight | in-cone, whole flight | in-cone, window | range at end, ft | "
            "aspect at end, deg | height change, ft | note |",
            "|---|---|---|---|---|---|---|---|",
            *table,
            "",
            *(
                f"The what-if {c} ran past the flight's end and was clipped to it.\n"
                for c in clipped
            ),
            "![whatif](whatif.png)",
            "",
        ]
    return "\n".join(parts)
