"""The scripted lead: maneuver plans as plain data, a seeded plan generator, and the autopilot."""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from typing import Annotated

import numpy as np
from annotated_types import Ge, Gt, Interval, Unit

from fieldrules import NonEmpty, Span, StrictSpan, settings

__all__ = ["KINDS", "LeadAutopilot", "PlanConfig", "Segment", "parse_plan", "random_plan"]

KINDS = (
    "straight",  # wings level, altitude held
    "turn",  # level turn at bank_deg towards direction
    "climb",  # wings level at +gamma_deg, until alt_change_ft if given
    "descent",  # wings level at -gamma_deg, until alt_change_ft if given
    "climbing_turn",  # turn and climb together
    "descending_turn",  # turn and descend together
    "reversal",  # the previous turn at the same bank, the other way
)
_TURNING = {"turn", "climbing_turn", "descending_turn", "reversal"}
_CLIMBING = {"climb": 1.0, "climbing_turn": 1.0, "descent": -1.0, "descending_turn": -1.0}
MAX_BANK_DEG = 75.0
MAX_GAMMA_DEG = 20.0


@dataclass(frozen=True)
class Segment:
    """One maneuver of the lead's plan. A plan is a list of these (or of equivalent dicts)."""

    kind: str
    """One of KINDS."""
    duration_s: float
    """How long the maneuver lasts, s (> 0)."""
    bank_deg: float = 0.0
    """Bank magnitude of a turn, deg in [0, 75]; a reversal takes the previous turn's."""
    direction: str = "right"
    """Turn direction, "left" or "right"; a reversal takes the opposite of the previous turn's."""
    gamma_deg: float = 0.0
    """Flight-path angle magnitude of a climb or descent, deg in [0, 20]."""
    alt_change_ft: float | None = None
    """Altitude change magnitude at which a climb or descent levels off; None: fly the duration."""

    def signed_bank_rad(self) -> float:
        """Bank target, rad: positive right."""
        sign = 1.0 if self.direction == "right" else -1.0
        return sign * math.radians(self.bank_deg) if self.kind in _TURNING else 0.0

    def climb_sign(self) -> float:
        """+1 climbing, -1 descending, 0 level."""
        return _CLIMBING.get(self.kind, 0.0)


def _check(cond: bool, index: int, message: str) -> None:
    if not cond:
        raise ValueError(f"lead_plan[{index}]: {message}")


def _number(value: object) -> bool:
    """A finite real number (a bool or a string is not one)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def parse_plan(plan: Iterable[Segment | Mapping]) -> tuple[Segment, ...]:
    """Validate a plan and resolve reversals; ValueError names the bad segment and why."""
    segments: list[Segment] = []
    for i, item in enumerate(plan):
        if isinstance(item, Segment):
            seg = item
        elif isinstance(item, Mapping):
            unknown = set(item) - set(Segment.__dataclass_fields__)
            _check(not unknown, i, f"unknown field(s) {sorted(unknown)}")
            _check("kind" in item and "duration_s" in item, i, "needs 'kind' and 'duration_s'")
            seg = Segment(**item)
        else:
            raise ValueError(
                f"lead_plan[{i}]: expected a Segment or a dict, got {type(item).__name__}"
            )
        _check(
            isinstance(seg.kind, str) and seg.kind in KINDS,
            i,
            f"unknown maneuver {seg.kind!r}; known: {', '.join(KINDS)}",
        )
        _check(
            _number(seg.duration_s) and seg.duration_s > 0,
            i,
            f"duration_s must be a positive number, got {seg.duration_s!r}",
        )
        _check(
            _number(seg.bank_deg) and 0.0 <= seg.bank_deg <= MAX_BANK_DEG,
            i,
            f"bank_deg must be a number in [0, {MAX_BANK_DEG}], got {seg.bank_deg!r}",
        )
        _check(
            _number(seg.gamma_deg) and 0.0 <= seg.gamma_deg <= MAX_GAMMA_DEG,
            i,
            f"gamma_deg must be a number in [0, {MAX_GAMMA_DEG}], got {seg.gamma_deg!r}",
        )
        _check(
            isinstance(seg.direction, str) and seg.direction in ("left", "right"),
            i,
            f"direction must be 'left' or 'right', got {seg.direction!r}",
        )
        _check(
            seg.alt_change_ft is None or (_number(seg.alt_change_ft) and seg.alt_change_ft > 0),
            i,
            f"alt_change_ft must be a number > 0 or None, got {seg.alt_change_ft!r}",
        )
        if seg.kind == "reversal":
            previous = next((s for s in reversed(segments) if s.kind in _TURNING), None)
            _check(previous is not None, i, "a reversal needs an earlier turn to reverse")
            assert previous is not None
            flipped = "left" if previous.direction == "right" else "right"
            seg = replace(seg, bank_deg=previous.bank_deg, direction=flipped)
        segments.append(seg)
    if not segments:
        raise ValueError("lead_plan is empty")
    return tuple(segments)


@settings
class PlanConfig:
    """Ranges of the random plan generator."""

    duration_s: Annotated[float, Gt(0), Unit("s")] = 130.0
    """Total plan length, s (a little over an episode)."""
    lead_in_s: Span[Annotated[float, Ge(0), Unit("s")]] = (3.0, 8.0)
    """Straight flight before the first maneuver, s."""
    segment_s: Span[Annotated[float, Gt(0), Unit("s")]] = (8.0, 25.0)
    """Duration of each later maneuver, s."""
    bank_deg: Span[Annotated[float, Interval(ge=0, le=90), Unit("deg")]] = (20.0, 60.0)
    """Turn bank magnitudes, deg."""
    gamma_deg: Span[Annotated[float, Interval(ge=0, le=45), Unit("deg")]] = (3.0, 8.0)
    """Climb and descent flight-path magnitudes, deg."""
    alt_band_ft: StrictSpan[Annotated[float, Gt(0), Unit("ft")]] = (9_000.0, 22_000.0)
    """Altitudes a generated plan stays between, ft."""
    weights: NonEmpty[Annotated[float, Ge(0)]] = (0.15, 0.25, 0.1, 0.1, 0.15, 0.15, 0.1)
    """Probability of each of KINDS, in order."""


def random_plan(
    rng: np.random.Generator, start_alt_ft: float, config: PlanConfig = PlanConfig()
) -> tuple[Segment, ...]:
    """A seeded plan that stays inside config.alt_band_ft starting from start_alt_ft."""
    lo, hi = config.alt_band_ft
    probs = np.asarray(config.weights, dtype=float)
    probs = probs / probs.sum()
    plan = [Segment("straight", float(rng.uniform(*config.lead_in_s)))]
    total, alt, last_turn = plan[0].duration_s, start_alt_ft, None
    while total < config.duration_s:
        kind = str(rng.choice(KINDS, p=probs))
        duration = float(rng.uniform(*config.segment_s))
        if kind == "reversal" and last_turn is None:
            kind = "turn"
        seg = Segment(kind, duration)
        if kind in _TURNING and kind != "reversal":
            seg = replace(
                seg,
                bank_deg=float(rng.uniform(*config.bank_deg)),
                direction=str(rng.choice(("left", "right"))),
            )
        sign = _CLIMBING.get(kind, 0.0)
        if sign:
            gamma = float(rng.uniform(*config.gamma_deg))
            room = (hi - alt) if sign > 0 else (alt - lo)
            # The plan's own altitude change, capped to the room left in the band.
            change = min(room, duration * 600.0 * math.sin(math.radians(gamma)))
            if change < 300.0:  # no room this way: fly the other way
                kind = {
                    "climb": "descent",
                    "descent": "climb",
                    "climbing_turn": "descending_turn",
                    "descending_turn": "climbing_turn",
                }[kind]
                sign = -sign
                room = (hi - alt) if sign > 0 else (alt - lo)
                change = min(room, duration * 600.0 * math.sin(math.radians(gamma)))
            seg = replace(seg, kind=kind, gamma_deg=gamma, alt_change_ft=max(change, 1.0))
            alt += sign * seg.alt_change_ft
        plan.append(seg)
        if kind in _TURNING:
            last_turn = seg
        total += duration
    return parse_plan(plan)


@dataclass(frozen=True)
class LeadAutopilotGains:
    """Outer loops of the lead, run at the agent rate."""

    k_alt: float = 0.08
    """Altitude hold: climb rate per ft of altitude error, 1/s."""
    max_hold_gamma_deg: float = 5.0
    """Altitude hold: steepest correction, deg."""
    bank_slew_dps: float = 20.0
    """Bank target slew rate, deg/s."""
    gamma_slew_dps: float = 3.0
    """Flight-path target slew rate, deg/s."""


class LeadAutopilot:
    """Turns the plan into bank and flight-path targets for the lead's native attitude hold."""

    def __init__(self, plan: tuple[Segment, ...], gains: LeadAutopilotGains = LeadAutopilotGains()):
        self.plan = plan
        self.gains = gains
        self._ends = list(itertools.accumulate(s.duration_s for s in plan))
        self.reset(float("nan"))

    def reset(self, alt_ft: float) -> None:
        """Start the plan at altitude alt_ft, wings level."""
        self._index = -1
        self._hold_alt = alt_ft
        self._seg_start_alt = alt_ft
        self._phi = 0.0
        self._gamma = 0.0

    def segment_at(self, t_s: float) -> int:
        """Index of the segment flown at time t_s (the last one holds after the plan ends)."""
        return min(bisect.bisect_right(self._ends, t_s), len(self.plan) - 1)

    def targets(self, t_s: float, alt_ft: float, vt_fps: float, dt_s: float) -> tuple[float, float]:
        """(bank, flight-path) targets in rad for time t_s, slewed over dt_s."""
        index = self.segment_at(t_s)
        seg = self.plan[index]
        if index != self._index:
            self._index = index
            self._seg_start_alt = alt_ft
            if seg.climb_sign() == 0.0:
                self._hold_alt = alt_ft if math.isnan(self._hold_alt) else self._hold_alt
        g = self.gains
        sign = seg.climb_sign()
        level = True
        if sign:
            done = (
                seg.alt_change_ft is not None
                and sign * (alt_ft - self._seg_start_alt) >= seg.alt_change_ft
            )
            if done:
                self._hold_alt = self._seg_start_alt + sign * seg.alt_change_ft
            else:
                level = False
                gamma_cmd = sign * math.radians(seg.gamma_deg)
                self._hold_alt = alt_ft
        if level:
            climb_rate = g.k_alt * (self._hold_alt - alt_ft)
            limit = math.radians(g.max_hold_gamma_deg)
            gamma_cmd = max(-limit, min(limit, math.asin(max(-1, min(1, climb_rate / vt_fps)))))
        self._phi = _slew(self._phi, seg.signed_bank_rad(), math.radians(g.bank_slew_dps) * dt_s)
        self._gamma = _slew(self._gamma, gamma_cmd, math.radians(g.gamma_slew_dps) * dt_s)
        return self._phi, self._gamma


def _slew(current: float, target: float, step: float) -> float:
    return current + max(-step, min(step, target - current))
