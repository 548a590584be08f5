"""Flights: worker count never changes results; summaries agree with the traces."""

import numpy as np
import pytest

from aircraft.hand_plans import HAND_PLANS
from aircraft.lead import parse_plan
from aircraft.planner import Planner, PlannerConfig
from aircraft.teacher import Teacher
from aircraft.trail_env import OBSERVATION_NAMES, TrailConfig, TrailEnv
from pipeline.flying.backbone import Backbone
from pipeline.flying.flights import FlightPool, Sortie, fly

CONFIG = TrailConfig(episode_s=5.0)


def _tiny_backbone(seed=0):
    rng = np.random.default_rng(seed)
    layers = [(rng.normal(0, 0.3, (8, len(OBSERVATION_NAMES))), np.zeros(8))]
    return Backbone(layers, (rng.normal(0, 0.3, (2, 8)), np.zeros(2)), -np.ones(2), np.ones(2))


def test_same_flights_with_one_or_two_workers():
    bb = _tiny_backbone()
    sorties = [Sortie(seed=s, backbone=bb, noise=0.1, beta=0.5, label=True) for s in (1, 2, 3)]
    with FlightPool(CONFIG, 1) as one, FlightPool(CONFIG, 2) as two:
        a, b = list(one.map(sorties)), list(two.map(sorties))
    for fa, fb in zip(a, b, strict=True):
        assert fa.summary == fb.summary
        for key in fa.trace:
            np.testing.assert_array_equal(fa.trace[key], fb.trace[key])


def test_trace_and_summary_agree():
    env, teacher = TrailEnv(CONFIG), Teacher(CONFIG)
    bb = _tiny_backbone()
    flight = fly(env, teacher, Sortie(seed=4, backbone=bb, label=True))
    tr, s = flight.trace, flight.summary
    assert s["steps"] == len(tr["obs"]) == CONFIG.max_steps
    assert s["in_cone"] == tr["in_cone"].sum() / CONFIG.max_steps
    np.testing.assert_allclose(s["return"], tr["reward"].sum())
    np.testing.assert_allclose(tr["y"], bb.act(tr["obs"]), atol=1e-6)  # batched vs one by one
    np.testing.assert_array_equal(tr["flown"], tr["y"])
    assert np.isfinite(tr["coach"]).all() and tr["truncated"][-1]
    assert s["termination"] == "time_limit"
    teacher_flight = fly(env, teacher, Sortie(seed=4))
    np.testing.assert_array_equal(teacher_flight.trace["flown"], teacher_flight.trace["coach"])
    assert np.isnan(teacher_flight.trace["y"]).all()


PLANNER = PlannerConfig(horizon_s=2.0, samples=16)


def test_a_planner_sortie_labels_every_state_as_the_planner_flown_alone_would():
    """The coach is asked at every step, so its labels are its own flight's decisions."""
    env = TrailEnv(CONFIG)
    planner = Planner(CONFIG, PLANNER)
    flight = fly(env, planner, Sortie(seed=6, coach="planner", plan="hard_reversals"))
    assert env.plan == parse_plan(HAND_PLANS["hard_reversals"])
    np.testing.assert_array_equal(flight.trace["flown"], flight.trace["coach"])
    assert flight.summary["plan"] == "hard_reversals"
    again = Planner(CONFIG, PLANNER)
    _, info = TrailEnv(CONFIG).reset(seed=6, options={"lead_plan": HAND_PLANS["hard_reversals"]})
    again.reset(env.plan, env.lead_ic, 6)
    np.testing.assert_array_equal(again.act(info), flight.trace["coach"][0])


def test_a_pool_flies_the_planner_only_when_given_its_config():
    with FlightPool(CONFIG, 1, PLANNER) as pool:
        (flight,) = pool.map([Sortie(seed=2, coach="planner")])
    assert flight.summary["termination"] == "time_limit"
    with FlightPool(CONFIG, 1) as pool, pytest.raises(ValueError, match="no planner"):
        list(pool.map([Sortie(seed=2, coach="planner")]))


@pytest.mark.parametrize(("field", "value"), [("coach", "oracle"), ("plan", "barrel_roll")])
def test_a_sortie_names_its_bad_field(field, value):
    with pytest.raises(ValueError, match=f"Sortie.{field}"):
        Sortie(seed=0, **{field: value})


def test_a_coach_that_is_never_asked_is_not_reset_and_counts_no_fallbacks():
    env, planner = TrailEnv(CONFIG), Planner(CONFIG, PLANNER)
    planner.fallbacks = 7  # left from an earlier flight
    resets = []
    planner.reset = lambda *a: resets.append(a)
    flight = fly(env, planner, Sortie(seed=3, backbone=_tiny_backbone(), coach="planner"))
    assert resets == [] and flight.summary["fallbacks"] == 0
    assert np.isnan(flight.trace["coach"]).all()


def test_a_replayed_prefix_lands_on_the_recorded_state_and_until_cuts_the_flight():
    env, teacher = TrailEnv(CONFIG), Teacher(CONFIG)
    bb = _tiny_backbone()
    whole = fly(env, teacher, Sortie(seed=5, backbone=bb))
    k, until = 17, 3.0
    part = fly(
        env, teacher, Sortie(seed=5, backbone=bb, prefix=whole.trace["flown"][:k], until_s=until)
    )
    steps = round(until * CONFIG.agent_hz) - k
    assert part.summary["steps"] == len(part.trace["t_s"]) == steps
    assert part.summary["termination"] == "until" and part.trace["truncated"][-1]
    for key in ("obs", "chase", "lead", "chase_geodetic", "y", "range_ft"):
        np.testing.assert_array_equal(part.trace[key], whole.trace[key][k : k + steps])
    assert part.summary["in_cone"] == part.trace["in_cone"].mean()


def test_a_pilot_that_steers_by_the_step_is_asked_with_obs_and_info():
    class Steering:
        def __init__(self):
            self.seen = []

        def latent(self, x):
            return np.zeros((len(x), 1))

        def head(self, z):
            raise AssertionError("head_at must be asked instead")

        def head_at(self, z, obs, info):
            self.seen.append((obs.copy(), info["t_s"]))
            return np.array([0.5, -0.5], np.float32)

    pilot = Steering()
    flight = fly(TrailEnv(CONFIG), Teacher(CONFIG), Sortie(seed=1, backbone=pilot, until_s=0.5))
    np.testing.assert_array_equal(flight.trace["flown"], np.tile([0.5, -0.5], (5, 1)))
    assert [t for _, t in pilot.seen] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(np.stack([o for o, _ in pilot.seen]), flight.trace["obs"])


def test_a_prefix_that_ends_the_flight_is_refused():
    with pytest.raises(ValueError, match="nothing is left to fly"):
        fly(
            TrailEnv(CONFIG),
            Teacher(CONFIG),
            Sortie(seed=1, backbone=_tiny_backbone(), prefix=np.zeros((CONFIG.max_steps, 2))),
        )
