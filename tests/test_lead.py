"""Lead plans: validation, the seeded generator, and stable flight of generated plans."""

import math

import gymnasium
import numpy as np
import pytest

import aircraft
from aircraft.lead import KINDS, PlanConfig, Segment, parse_plan, random_plan


def test_parse_accepts_dicts_and_resolves_reversal():
    plan = parse_plan(
        [
            {"kind": "turn", "duration_s": 10, "bank_deg": 40, "direction": "left"},
            {"kind": "reversal", "duration_s": 10},
        ]
    )
    assert plan[1].direction == "right" and plan[1].bank_deg == 40
    assert plan[1].signed_bank_rad() == pytest.approx(math.radians(40))


@pytest.mark.parametrize(
    "bad, message",
    [
        ([{"kind": "barrel_roll", "duration_s": 5}], "unknown maneuver"),
        ([{"kind": "turn", "duration_s": -1, "bank_deg": 30}], "duration_s"),
        ([{"kind": "turn", "duration_s": 5, "bank_deg": 95}], "bank_deg"),
        ([{"kind": "reversal", "duration_s": 5}], "earlier turn"),
        ([{"kind": "straight"}], "duration_s"),
        ([{"kind": "straight", "duration_s": 5, "speed": 3}], "unknown field"),
        ([{"kind": "turn", "duration_s": 5, "bank_deg": "45"}], "bank_deg must be a number"),
        ([{"kind": "straight", "duration_s": True}], "duration_s must be a positive number"),
        ([{"kind": "climb", "duration_s": 5, "gamma_deg": None}], "gamma_deg must be a number"),
        ([{"kind": "turn", "duration_s": 5, "direction": 1}], "direction must be"),
        ([{"kind": ["turn"], "duration_s": 5}], "unknown maneuver"),
        ([{"kind": "climb", "duration_s": 5, "alt_change_ft": "9"}], "alt_change_ft"),
        ([], "empty"),
    ],
)
def test_bad_plans_raise_value_error(bad, message):
    with pytest.raises(ValueError, match=message):
        parse_plan(bad)


def test_gymnasium_make_rejects_bad_plan():
    with pytest.raises(ValueError, match="unknown maneuver"):
        gymnasium.make(aircraft.ENV_ID, lead_plan=[{"kind": "loop", "duration_s": 3}])


def test_random_plan_is_seeded_and_covers_the_episode():
    a = random_plan(np.random.default_rng(3), 15_000.0)
    b = random_plan(np.random.default_rng(3), 15_000.0)
    assert a == b
    assert sum(s.duration_s for s in a) >= PlanConfig().duration_s
    kinds = {s.kind for seed in range(30) for s in random_plan(np.random.default_rng(seed), 15e3)}
    assert kinds == set(KINDS)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lead_flies_generated_plans_stably(seed):
    env = aircraft.TrailEnv(aircraft.TrailConfig(lost_lead_ft=1e12))  # the chase flies on too
    env.reset(seed=seed)
    # The altitudes the plan levels off at, from its own climbs and descents.
    levels = [env.lead_state.alt_ft]
    for seg in env.plan:
        if seg.climb_sign():
            levels.append(levels[-1] + seg.climb_sign() * seg.alt_change_ft)
    bank_errors, alts, steady = [], [], 0
    for _ in range(env.config.max_steps):
        _, _, terminated, _, _ = env.step(np.zeros(2))
        assert not terminated
        lead = env.lead_state
        assert np.all(np.isfinite(lead.pos)) and np.all(np.isfinite(lead.vel))
        phi_target = env.lead.value("ap/phi-target-rad")
        seg = env.plan[env.autopilot.segment_at(env.t_s)]
        steady = steady + 1 if abs(phi_target - seg.signed_bank_rad()) < 1e-9 else 0
        if steady > 20:  # 2 s past the end of the bank slew
            bank_errors.append(abs(lead.euler[0] - phi_target))
        alts.append(lead.alt_ft)
    assert len(bank_errors) > 300
    assert np.percentile(np.degrees(bank_errors), 95) < 5.0
    assert min(levels) - 400 < min(alts) and max(alts) < max(levels) + 400, (
        levels,
        min(alts),
        max(alts),
    )


def test_user_plan_is_flown():
    plan = [Segment("turn", 30.0, bank_deg=45.0, direction="left")]
    env = gymnasium.make(aircraft.ENV_ID, lead_plan=plan)
    env.reset(seed=0)
    for _ in range(60):
        env.step(np.zeros(2, dtype=np.float32))
    assert math.degrees(env.unwrapped.lead_state.euler[0]) == pytest.approx(-45.0, abs=3.0)
