"""Flights: worker count never changes results; summaries agree with the traces."""

import numpy as np

from aircraft.teacher import Teacher
from aircraft.trail_env import TrailConfig, TrailEnv
from pipeline.backbone import Backbone
from pipeline.flights import FlightPool, Sortie, fly

CONFIG = TrailConfig(episode_s=5.0)


def _tiny_backbone(seed=0):
    rng = np.random.default_rng(seed)
    layers = [(rng.normal(0, 0.3, (8, 24)), np.zeros(8))]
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
    assert np.isfinite(tr["teacher"]).all() and tr["truncated"][-1]
    assert s["termination"] == "time_limit"
    teacher_flight = fly(env, teacher, Sortie(seed=4))
    np.testing.assert_array_equal(teacher_flight.trace["flown"], teacher_flight.trace["teacher"])
    assert np.isnan(teacher_flight.trace["y"]).all()
