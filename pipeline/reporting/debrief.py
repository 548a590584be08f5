"""The debrief's words: the flight told at each concept change and violation, and what each
what-if changed, in markdown.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from aircraft.trail_env import ACTION_NAMES
from pipeline.concepts import SPEC, TREATMENT_COLUMNS, joint_name
from pipeline.flying.flights import Flight
from pipeline.flying.whatif import WhatIf
from pipeline.tables.shared import RunKey

__all__ = ["active_names", "debrief_markdown", "joint_names", "moments", "narrate", "stick_words",
           "whatif_changes"]  # fmt: skip



def stick_words(da: np.ndarray, floor: float = 1e-3) -> str:
    """What a local effect (pitch, roll) asks of the stick, in a pilot's words."""
    words = []
    order = np.argsort(-np.abs(da))
    for k in order:
        if abs(da[k]) < max(floor, 0.25 * float(np.abs(da).max())):
            continue
        if ACTION_NAMES[k] == "pitch":
            words.append("pull harder" if da[k] > 0 else "ease off the pull")
        else:
            words.append("roll right" if da[k] > 0 else "roll left")
    return ", ".join(words)


def _agreement(cos: float) -> str:
    if math.isnan(cos):
        return "no interventional estimate"
    word = "agrees" if cos >= 0.5 else "partly agrees" if cos > 0.0 else "disagrees"
    return f"the data's interventional effect {word} (cos {cos:+.2f})"


def active_names(row: pd.Series) -> list[str]:
    """The concepts the geometry labels active at a step, pair by pair."""
    return [SPEC.names[2 * p + (0 if row[c] else 1)] for p, c in enumerate(TREATMENT_COLUMNS)]


def _concept_line(row: pd.Series, name: str) -> str:
    pair = SPEC.pair_names[SPEC.names.index(name) // 2]
    score = row[f"score_{pair}"]
    believes = pair.split("_")[0 if score > 0 else 1]
    da = np.array([row[f"da_{name}_{a}"] for a in ACTION_NAMES])
    held = "holds it too" if believes == name else f"reads {believes}"
    words = stick_words(da)
    does = f"pushes the stick to {words}" if words else "barely moves the stick"
    return (f"**{name}** (the wrapper {held}, score {score:+.1f}): {does} (Δâ pitch "
            f"{da[0]:+.3f}, roll {da[1]:+.3f}); {_agreement(row[f'cos_{name}'])}")  # fmt: skip


def joint_names(steps: pd.DataFrame) -> list[str]:
    """Each step's joint concept label, e.g. Lag-Dive."""
    return [joint_name(bool(a), bool(b)) for a, b in
            zip(steps["concept_lead"], steps["concept_climb"], strict=True)]  # fmt: skip


def moments(steps: pd.DataFrame) -> list[tuple[int, str]]:
    """(row index, what happened) at each change of the active concepts and each exit from or
    return to the cone, in time order; the first step opens the flight."""
    joint = joint_names(steps)
    cone = steps["in_cone"].to_numpy()
    out = [(0, f"Start: {joint[0]}, {'inside' if cone[0] else 'outside'} the cone")]
    for i in range(1, len(steps)):
        if joint[i] != joint[i - 1]:
            out.append((i, f"{joint[i - 1]} → {joint[i]}"))
        if cone[i] != cone[i - 1]:
            out.append((i, "back inside the cone" if cone[i] else "cone violation: leaves the cone"))
    return out


def narrate(steps: pd.DataFrame) -> list[str]:
    """The flight in a pilot's words, one Markdown item per moment (see `moments`)."""
    lines, last = [], -1
    for i, what in moments(steps):
        row = steps.iloc[i]
        head = f"- **t = {row['t_s']:.1f} s**, {what}: range {row['range_ft']:.0f} ft, aspect " \
               f"{row['aspect_deg']:.1f}°"
        lines.append(head + ".")
        if i != last:  # a second moment at the same step: its concepts are already told
            lines += [f"  - {_concept_line(row, n)}" for n in active_names(row)]
        last = i
    return lines


def whatif_changes(factual: pd.DataFrame, whatif: WhatIf, f: pd.DataFrame, swapped: tuple[int, int],
             hz: int) -> list[str]:  # fmt: skip
    k0, k1 = round(whatif.start_s * hz), min(round(whatif.end_s * hz), len(factual) - 1, len(f) - 1)
    win = slice(k0, k1)

    def cells(g: pd.DataFrame) -> list[str]:
        return [f"{g['in_cone'].mean():.3f}", f"{g['in_cone'].iloc[win].mean():.3f}",
                f"{g['range_ft'].iloc[k1]:.0f}", f"{g['aspect_deg'].iloc[k1]:.1f}",
                f"{-(g['chase_pos_d'].iloc[k1] - g['chase_pos_d'].iloc[k0]):+.0f}"]  # fmt: skip

    note = f"{swapped[0]} steps swapped, {swapped[1]} of them already {whatif.concept}"
    if swapped[1] == swapped[0]:
        note += ": the flight flew it anyway, so the swap only redraws it"
    return [f"| {whatif.label} | as flown | " + " | ".join(cells(factual)) + " | |",
            f"| {whatif.label} | what-if | " + " | ".join(cells(f)) + f" | {note} |"]


def debrief_markdown(key: RunKey, seed: int, steps: pd.DataFrame, flight: Flight, table: list[str],
              clipped: list[str]) -> str:  # fmt: skip
    s = flight.summary
    parts = [
        f"# Debrief: {key.name}, held-out flight {seed}",
        "",
        f"{s['steps']} steps, in the cone {s['in_cone']:.1%} of the flight, "
        f"{s['time_outside_s']:.1f} s outside; ended by `{s['termination']}`. The replay is "
        f"`flight.acmi` (Tacview). Active concepts are the geometry's labels; the wrapper's "
        f"score is > 0 for a pair's first concept. Δâ is what the concept does to the stick "
        f"(pitch > 0 pulls, roll > 0 rolls right); the interventional effect is what the data "
        f"say it does.",
        "",
        "![track](track.png)",
        "",
        "![timeline](timeline.png)",
        "",
        "## The flight",
        "",
        *narrate(steps),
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
            "aspect at end, deg | height change, ft | |",
            "|---|---|---|---|---|---|---|---|",
            *table,
            "",
            *(f"The what-if {c} ran past the flight's end and was clipped to it.\n" for c in clipped),
            "![whatif](whatif.png)",
            "",
        ]
    return "\n".join(parts)
