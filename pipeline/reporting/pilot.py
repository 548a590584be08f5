"""A flight in a pilot's terms: the chase's state per step (bank, load factor, closure), a
concept's push on the stick in g and deg/s, the lead's maneuvers, why the chase left the cone
and how the flight ended.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from aircraft.geometry import Cone, aspect_overshoot_deg, range_overshoot_ft
from aircraft.lead import Segment
from aircraft.trail_env import STATE_NAMES, TIME_LIMIT, TrailConfig

__all__ = [
    "Excursion",
    "Stick",
    "chase_states",
    "end_line",
    "excursions",
    "figure",
    "plan_lines",
    "runs",
    "state_words",
]

_FPS_PER_KT = 1.6878098571


@dataclass(frozen=True)
class Stick:
    """The action's scaling (TrailConfig): one unit of the pitch channel moves the load-factor
    command by `g_per_unit` g, one of the roll channel the roll-rate command by `deg_s_per_unit`
    deg/s, each per agent step."""

    g_per_unit: float
    deg_s_per_unit: float
    step_s: float

    @classmethod
    def of(cls, env: TrailConfig) -> Stick:
        return cls(env.max_delta_nz, math.degrees(env.max_delta_p_rps), 1.0 / env.agent_hz)

    def push(self, da: Sequence[float], floor: float = 1e-3) -> str:
        """What a local effect (pitch, roll in action units) asks of the stick, e.g. `pull
        +0.05 g, roll right 2.9°/s` per step; '' when it barely moves it."""
        pitch, roll = float(da[0]), float(da[1])
        big = max(abs(pitch), abs(roll))
        words = []
        if abs(pitch) >= max(floor, 0.25 * big):
            g = pitch * self.g_per_unit
            words.append(f"{'pull' if g > 0 else 'ease off'} {figure(abs(g))} g")
        if abs(roll) >= max(floor, 0.25 * big):
            rate = roll * self.deg_s_per_unit
            words.append(f"roll {'right' if rate > 0 else 'left'} {figure(abs(rate), 1)}°/s")
        return ", ".join(words)


def figure(x: float, decimals: int = 2) -> str:
    """`x` to `decimals` places, or to two significant digits where that would hide it
    (0.0043, not 0.00)."""
    return f"{x:.{decimals}f}" if x == 0 or abs(x) >= 10.0 ** (1 - decimals) else f"{x:.2g}"


def runs(values: Sequence) -> list[tuple[int, int]]:
    """(first, end) of each run of equal values, end exclusive, in order."""
    values = np.asarray(values)
    cuts = [0, *(np.flatnonzero(values[1:] != values[:-1]) + 1).tolist(), len(values)]
    return list(itertools.pairwise(cuts)) if len(values) else []


def chase_states(flight_trace: dict[str, np.ndarray], steps: pd.DataFrame, hz: int) -> pd.DataFrame:
    """Per step of the flight: the chase's bank and pitch (deg), load factor (g), altitude (ft),
    speed (kt) and closure on the lead (ft/s, > 0 closing)."""
    chase = np.asarray(flight_trace["chase"])[: len(steps)]
    col = {n: chase[:, STATE_NAMES.index(n)] for n in ("phi", "theta", "alt_ft", "vt_fps", "nz")}
    rng = steps["range_ft"].to_numpy(np.float64)
    closure = -np.gradient(rng) * hz if len(rng) > 1 else np.zeros(len(rng))
    return pd.DataFrame(
        {
            "bank_deg": np.degrees(col["phi"]),
            "pitch_deg": np.degrees(col["theta"]),
            "nz_g": col["nz"],
            "alt_ft": col["alt_ft"],
            "speed_kt": col["vt_fps"] / _FPS_PER_KT,
            "closure_fps": closure,
        }
    )


def state_words(state: pd.Series, row: pd.Series) -> str:
    """The chase at one step: bank, load factor, range, aspect and closure."""
    bank = state["bank_deg"]
    side = (
        "wings level"
        if abs(bank) < 5
        else f"{abs(bank):.0f}° {'right' if bank > 0 else 'left'} bank"
    )
    closing = state["closure_fps"]
    close = (
        f"closing {closing:.0f} ft/s"
        if closing >= 0.5
        else (f"opening {-closing:.0f} ft/s" if closing <= -0.5 else "range steady")
    )
    return (
        f"{side}, {state['nz_g']:.1f} g, range {row['range_ft']:,.0f} ft, aspect "
        f"{row['aspect_deg']:.0f}°, {close}"
    )


def _segment_words(seg: Segment) -> str:
    bank, gamma = f"at {seg.bank_deg:.0f}° bank", f"{seg.gamma_deg:.0f}°"
    return {
        "straight": "straight and level",
        "turn": f"a {seg.direction} turn {bank}",
        "climb": f"a climb at {gamma}",
        "descent": f"a descent at {gamma}",
        "climbing_turn": f"a climbing {seg.direction} turn {bank}, {gamma} up",
        "descending_turn": f"a descending {seg.direction} turn {bank}, {gamma} down",
        "reversal": f"a reversal to the {seg.direction} {bank}",
    }.get(seg.kind, seg.kind.replace("_", " "))


def plan_lines(plan: Sequence[Segment], flight_s: float) -> list[str]:
    """The lead's maneuvers that began before the flight's end, with their times."""
    out, t = [], 0.0
    for seg in plan:
        if t >= flight_s:
            break
        end = min(t + seg.duration_s, flight_s)
        out.append(f"{t:.0f} to {end:.0f} s: {_segment_words(seg)}")
        t += seg.duration_s
    return out


def _side(range_ft: float, aspect_deg: float, cone: Cone) -> str:
    """Which side of the cone a point outside it is on, in a pilot's words."""
    sides = []
    if range_ft > cone.max_range_ft:
        sides.append(f"fell behind (range {range_ft:,.0f} ft > {cone.max_range_ft:,.0f})")
    elif range_ft < cone.min_range_ft:
        sides.append(f"closed in too tight (range {range_ft:,.0f} ft < {cone.min_range_ft:,.0f})")
    if aspect_deg > cone.max_aspect_deg:
        sides.append(
            f"slid too far off the tail (aspect {aspect_deg:.1f}° > {cone.max_aspect_deg:g}°)"
        )
    elif aspect_deg < cone.min_aspect_deg:
        sides.append(
            f"drifted in line behind the lead (aspect {aspect_deg:.1f}° < {cone.min_aspect_deg:g}°)"
        )
    return " and ".join(sides) or "left the cone"


@dataclass(frozen=True)
class Excursion:
    """One stretch outside the cone: steps first..last, how far out and why."""

    first: int
    last: int
    back: bool
    """Whether the chase came back inside before the flight ended."""
    why: str
    """Which side of the cone it left by (at its first step outside)."""
    worst: str
    """The side at its worst step (largest overshoot), in the same words."""


def excursions(steps: pd.DataFrame, cone: Cone) -> list[Excursion]:
    """Every stretch of steps outside the cone, in time order."""
    out = ~steps["in_cone"].to_numpy(bool)
    rng, asp = steps["range_ft"].to_numpy(np.float64), steps["aspect_deg"].to_numpy(np.float64)
    over = (
        range_overshoot_ft(rng, cone).clip(0) / cone.max_range_ft
        + aspect_overshoot_deg(asp, cone).clip(0) / cone.max_aspect_deg
    )
    found = []
    for i, end in runs(out):
        if out[i]:
            k = i + int(np.argmax(over[i:end]))
            found.append(
                Excursion(
                    i,
                    end - 1,
                    end < len(out),
                    _side(rng[i], asp[i], cone),
                    _side(rng[k], asp[k], cone),
                )
            )
    return found


def end_line(termination: str, steps: pd.DataFrame, states: pd.DataFrame, planned_s: float) -> str:
    """How the flight ended and the chase's state at its last step."""
    last, s = steps.iloc[-1], states.iloc[-1]
    t = float(last["t_s"])
    how = (
        f"ran its full {planned_s:.0f} s"
        if termination == TIME_LIMIT
        else f"ended at {t:.1f} s of its {planned_s:.0f} s by `{termination}`"
    )
    drop = float(s["alt_ft"] - states["alt_ft"].iloc[0])
    height = f"{abs(drop):,.0f} ft {'below' if drop < 0 else 'above'} its start"
    nose = f"{abs(s['pitch_deg']):.0f}° nose-{'down' if s['pitch_deg'] < 0 else 'up'}"
    return (
        f"The flight {how}: the chase {abs(s['bank_deg']):.0f}° "
        f"{'right' if s['bank_deg'] > 0 else 'left'} bank, {nose}, {s['nz_g']:.1f} g, "
        f"{s['speed_kt']:.0f} kt, {height}; range {last['range_ft']:,.0f} ft, aspect "
        f"{last['aspect_deg']:.0f}°, {'inside' if last['in_cone'] else 'outside'} the cone."
    )
