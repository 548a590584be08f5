"""Lead plans written by hand, outside the random generator's ranges (`PlanConfig`).

The generator draws banks of 20-60 deg, climbs of 3-8 deg and maneuvers of 8-25 s. These plans
go past it: hard reversals at 70 deg, long steep turns, steep climbing and descending turns.
They test whether a policy flies trail beyond the distribution it was trained on. Each is plain
data, as `TrailEnv(lead_plan=...)` takes it, and lasts at least the 2-minute episode.
"""

from __future__ import annotations

__all__ = ["GENERATED", "HAND_PLANS"]

GENERATED = "generated"
"""The plan name of a flight whose lead plan the env draws from its seed (else a HAND_PLANS name)."""

HAND_PLANS: dict[str, tuple[dict, ...]] = {
    "hard_reversals": (
        {"kind": "straight", "duration_s": 5},
        {"kind": "turn", "duration_s": 15, "bank_deg": 70, "direction": "right"},
        {"kind": "reversal", "duration_s": 15},
        {"kind": "reversal", "duration_s": 15},
        {"kind": "reversal", "duration_s": 15},
        {"kind": "straight", "duration_s": 8},
        {"kind": "turn", "duration_s": 12, "bank_deg": 70, "direction": "left"},
        {"kind": "reversal", "duration_s": 12},
        {"kind": "reversal", "duration_s": 12},
        {"kind": "straight", "duration_s": 20},
    ),
    "long_steep_turns": (
        {"kind": "straight", "duration_s": 5},
        {"kind": "turn", "duration_s": 50, "bank_deg": 65, "direction": "left"},
        {"kind": "straight", "duration_s": 10},
        {"kind": "turn", "duration_s": 60, "bank_deg": 68, "direction": "right"},
    ),
    "climbing_and_descending_turns": (
        {"kind": "straight", "duration_s": 5},
        {
            "kind": "climbing_turn",
            "duration_s": 30,
            "bank_deg": 45,
            "direction": "right",
            "gamma_deg": 12,
            "alt_change_ft": 4000,
        },
        {
            "kind": "descending_turn",
            "duration_s": 30,
            "bank_deg": 50,
            "direction": "left",
            "gamma_deg": 14,
            "alt_change_ft": 5000,
        },
        {
            "kind": "climbing_turn",
            "duration_s": 25,
            "bank_deg": 55,
            "direction": "left",
            "gamma_deg": 10,
            "alt_change_ft": 3000,
        },
        {
            "kind": "descending_turn",
            "duration_s": 35,
            "bank_deg": 40,
            "direction": "right",
            "gamma_deg": 12,
            "alt_change_ft": 3000,
        },
    ),
}
