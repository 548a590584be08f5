"""The lookahead planner: an exact forecast of the lead, inputs it may see, a checked config."""

from dataclasses import replace

import numpy as np
import pytest

from aircraft.geometry import Cone
from aircraft.planner import ChaseModel, LeadForecast, Planner, PlannerConfig
from aircraft.teacher import Teacher
from aircraft.trail_env import G_FPS2, TrailConfig, TrailEnv, state_index

SHORT = TrailConfig(episode_s=3.0)
FAST = PlannerConfig(horizon_s=2.0, knot_s=1.0, samples=16)


def test_the_forecast_is_the_leads_own_flight():
    env = TrailEnv(SHORT)
    _, info = env.reset(seed=3)
    forecast = LeadForecast(SHORT)
    forecast.fly(env.plan, env.lead_ic, SHORT.max_steps)
    teacher = Teacher(SHORT)
    for step in range(SHORT.max_steps):
        np.testing.assert_array_equal(forecast.pos[step], info["lead"][:3])
        np.testing.assert_array_equal(forecast.vel[step], info["lead"][3:6])
        _, _, _, truncated, info = env.step(teacher.act(info))
        if truncated:
            break


def _flown(seed: int, steps: int, **config) -> tuple[TrailEnv, dict]:
    env = TrailEnv(TrailConfig(episode_s=3.0, **config))
    _, info = env.reset(seed=seed)
    teacher = Teacher(env.config)
    for _ in range(steps):
        _, _, _, _, info = env.step(teacher.act(info))
    return env, info


def test_same_states_and_plan_same_decision_whatever_else_differs():
    a_env, a_info = _flown(5, 4)
    b_env, b_info = _flown(5, 4, w_in_cone=3.0, w_action=0.5)  # reward terms it must not see
    for name in ("lead", "chase", "cmd", "t_s"):
        np.testing.assert_array_equal(a_info[name], b_info[name])
    decisions = []
    for env, info in ((a_env, a_info), (b_env, b_info)):
        planner = Planner(SHORT, FAST)
        planner.reset(env.plan, env.lead_ic, seed=5)
        seen = {k: info[k] for k in ("lead", "chase", "cmd", "t_s")}  # nothing else
        decisions.append(planner.act(seen))
    np.testing.assert_array_equal(*decisions)
    assert decisions[0].shape == (2,) and np.all(np.abs(decisions[0]) <= 1.0)


def test_no_feasible_candidate_falls_back_to_the_teacher(monkeypatch):
    env, info = _flown(2, 2)
    planner = Planner(SHORT, FAST)
    planner.reset(env.plan, env.lead_ic, seed=2)
    monkeypatch.setattr(planner, "_rollout", lambda *a: np.full(FAST.samples, np.nan))
    np.testing.assert_array_equal(planner.act(info), Teacher(SHORT).act(info))
    assert planner.fallbacks == 1 and planner.decisions == 1


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: PlannerConfig(horizon_s=0.0), "horizon_s"),
        (lambda: PlannerConfig(horizon_s=-1.0), "horizon_s"),
        (lambda: PlannerConfig(knot_s=20.0), "knot_s"),
        (lambda: PlannerConfig(samples=0), "samples"),
        (lambda: PlannerConfig(teacher_share=1.5), "teacher_share"),
        (lambda: PlannerConfig(guide="oracle"), "guide"),
        (lambda: PlannerConfig(temperature=0.0), "temperature"),
        (lambda: PlannerConfig(teacher_refresh_s=0.0), "teacher_refresh_s"),
        (lambda: PlannerConfig(nz_range=(3.0, 1.0)), "nz_range"),
        (lambda: ChaseModel(nz_wn=0.0), "nz_wn"),
        (lambda: Cone(min_aspect_deg=50.0, max_aspect_deg=40.0), "min_aspect_deg"),
        (lambda: Cone(min_range_ft=2000.0), "min_range_ft"),
    ],
)
def test_a_config_that_makes_no_sense_names_its_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


@pytest.mark.slow
def test_the_planner_beats_the_teacher_on_a_few_seeds():
    config = TrailConfig(episode_s=30.0)
    env = TrailEnv(config)
    scores = {"teacher": [], "planner": []}
    for seed in (10000, 10001):
        for name, policy in (("teacher", Teacher(config)), ("planner", Planner(config))):
            _, info = env.reset(seed=seed)
            if name == "planner":
                policy.reset(env.plan, env.lead_ic, seed)
            inside = 0
            for _ in range(config.max_steps):
                _, _, terminated, truncated, info = env.step(policy.act(info))
                inside += bool(info["in_cone"])
                if terminated or truncated:
                    break
            scores[name].append(inside / config.max_steps)
    assert np.mean(scores["planner"]) > np.mean(scores["teacher"]) + 0.1, scores


@pytest.mark.parametrize("autothrottle", [True, False])
def test_the_chase_model_follows_jsbsim_for_a_few_seconds(autothrottle):
    """Replayed commands on the point mass stay close to the F-16's own track (the fit), with
    the chase autothrottle and with the paper's fixed throttle."""
    from aircraft import point_mass
    from aircraft.planner import _dynamics, _model_state

    config = TrailConfig(episode_s=40.0, chase_autothrottle=autothrottle)
    env, teacher = TrailEnv(config), Teacher(config)
    rng = np.random.default_rng(0)
    _, info = env.reset(seed=7)
    infos, actions = [info], []
    for _ in range(config.max_steps):
        action = np.clip(teacher.act(info) + rng.normal(0.0, 0.2, 2), -1, 1).astype(np.float32)
        _, _, terminated, truncated, info = env.step(action)
        infos.append(info)
        actions.append(action)
        if terminated or truncated:
            break
    errors = []
    dynamics = _dynamics(config, PlannerConfig(model=ChaseModel()))
    for start in range(20, len(actions) - 30, 25):
        state, alt_ref = _model_state(infos[start]["chase"], *infos[start]["cmd"])
        for k in range(30):  # 3 s
            lead = infos[start + k]["lead"]
            alt, speed = (float(v) for v in lead[state_index("alt_ft", "vt_fps")])
            v_t = point_mass.speed_target(
                state,
                speed,
                alt + speed**2 / (2 * G_FPS2),
                float(np.linalg.norm(state[:3] - lead[:3])),
                alt_ref - state[2],
                dynamics,
            )
            point_mass.step(state, *map(float, actions[start + k]), dynamics, v_t)
        errors.append(float(np.linalg.norm(state[:3] - infos[start + 30]["chase"][:3])))
    assert np.median(errors) < 20.0 and max(errors) < 60.0, errors  # measured: 12 ft, 35 ft


def test_the_hand_written_plans_go_outside_the_generators_ranges():
    from aircraft.hand_plans import HAND_PLANS
    from aircraft.lead import PlanConfig, parse_plan

    ranges = PlanConfig()
    for name, plan in HAND_PLANS.items():
        segments = parse_plan(plan)
        assert sum(s.duration_s for s in segments) >= TrailConfig().episode_s, name
        outside = [
            s
            for s in segments
            if s.bank_deg > ranges.bank_deg[1]
            or s.gamma_deg > ranges.gamma_deg[1]
            or s.duration_s > ranges.segment_s[1]
        ]
        assert outside, f"{name} stays inside the generator's ranges"


def test_teacher_eval_flies_the_generated_and_the_hand_written_plans(capsys):
    from aircraft.hand_plans import HAND_PLANS
    from pipeline.reporting import teacher_eval

    teacher_eval.main(
        ["--policy", "teacher", "--episodes", "1", "--hand-seeds", "1", "--workers", "1"]
    )
    lines = capsys.readouterr().out.splitlines()
    flown = {
        tuple(line.split()[:2])
        for line in lines[1:]
        if line.startswith("  ") and len(line.split()) == 3
    }
    assert flown == {("generated", "10000"), *((name, "10000") for name in HAND_PLANS)}
    assert "held-out seeds, in-cone fraction over 1 flights:" in lines
    assert f"hand-written plans, in-cone fraction over {len(HAND_PLANS)} flights:" in lines
    with pytest.raises(SystemExit, match="unknown setting 'horizon'; did you mean horizon_s"):
        teacher_eval.main(["--set", "horizon=3"])


def _held_state(chase_pos, speed=600.0):
    """A point-mass state flying north level at wings level, its commands at rest (1 g, 0)."""
    from aircraft import point_mass

    s = dict.fromkeys(point_mass.STATE, 0.0)
    s.update(
        pos_n=chase_pos[0], pos_e=chase_pos[1], pos_d=chase_pos[2], speed=speed, nz=1.0, nz_cmd=1.0
    )
    return np.array([s[n] for n in point_mass.STATE])


@pytest.mark.parametrize(
    "offset", [(-1000.0, 600.0, 0.0), (-3000.0, 200.0, -100.0), (-400.0, 0, 0)]
)
def test_the_compiled_cost_is_the_cone_geometry_of_the_stepped_state(offset):
    """One step of the compiled cost against geometry.py's own range, aspect and excursion."""
    from aircraft import point_mass
    from aircraft.geometry import aspect_deg, band_excursion, range_ft
    from aircraft.planner import _dynamics, _shrunk, _weights

    # The fixed throttle: the step's speed law is not what this checks.
    env_cfg, pc = TrailConfig(chase_autothrottle=False), PlannerConfig()
    dyn, w = _dynamics(env_cfg, pc), _weights(env_cfg, pc)
    w[point_mass.COST.index("alt_ref")] = 15_000.0
    state = _held_state(offset)
    knots = np.array([[[1.0, 0.0]]])  # hold 1 g, wings level: action zero
    lead_pos, lead_vel = np.array([[0.0, 0.0, 0.0]]), np.array([[600.0, 0.0, 0.0]])
    cost = point_mass.horizon_costs(state, knots, 10, lead_pos, lead_vel, np.zeros(1), dyn, w)[0]
    stepped = state.copy()
    point_mass.step(stepped, 0.0, 0.0, dyn, 0.0)
    pos = stepped[:3]
    rng, asp = range_ft(lead_pos[0], pos), aspect_deg(lead_pos[0], lead_vel[0], pos)
    cone = _shrunk(env_cfg, pc.shrink)
    exc = float(band_excursion(asp, rng, cone))
    half_a = 0.5 * (cone.max_aspect_deg - cone.min_aspect_deg)
    half_r = 0.5 * (cone.max_range_ft - cone.min_range_ft)
    expected = (
        pc.w_outside * (exc > 0)
        + pc.w_excursion * exc**2
        + pc.w_center
        * (
            ((asp - cone.center_aspect_deg) / half_a) ** 2
            + ((rng - cone.center_range_ft) / half_r) ** 2
        )
    )
    assert cost == pytest.approx(expected, rel=1e-9, abs=1e-12)
    # Level flight at 1 g and wings level: the step is straight ahead at speed / agent_hz.
    np.testing.assert_allclose(pos - state[:3], (60.0, 0.0, 0.0), atol=0.05)


def test_the_teachers_plan_is_flown_once_per_refresh():
    """Flying the teacher's Python law is most of a decision's cost: once per teacher_refresh_s."""
    env, info = _flown(3, 1)
    planner = Planner(SHORT, replace(FAST, teacher_refresh_s=1.0))
    planner.reset(env.plan, env.lead_ic, seed=3)
    calls = []
    original = planner._fly_teacher
    planner._fly_teacher = lambda *a: calls.append(1) or original(*a)
    for k in range(10):
        planner.act({**info, "t_s": info["t_s"] + k / SHORT.agent_hz})
    assert len(calls) == 1


def _steady_trail(config: TrailConfig, slower_fps: float) -> dict:
    """info of a level chase at the teacher's cone point behind a level lead flying north,
    slower_fps slower than the lead, on the lead's heading with the commands at 1 g."""
    cone, speed = config.cone, 600.0
    asp = np.radians(cone.center_aspect_deg)
    lead = np.zeros(12)
    lead[state_index("vel_n", "alt_ft", "vt_fps", "nz")] = (speed, 15_000.0, speed, 1.0)
    chase = lead.copy()
    chase[state_index("pos_n", "pos_e")] = cone.center_range_ft * np.array(
        (-np.cos(asp), np.sin(asp))
    )
    chase[state_index("vel_n", "vt_fps")] = speed - slower_fps
    return {"lead": lead, "chase": chase, "cmd": (1.0, 0.0)}


def test_with_the_autothrottle_the_teacher_leaves_speed_to_the_throttle():
    """At the cone point but slow, the fixed-throttle teacher dives for speed (unloads); with
    the autothrottle it holds 1 g and wings level, since the throttle keeps the range."""
    fixed = Teacher(TrailConfig(chase_autothrottle=False)).act(_steady_trail(TrailConfig(), 40.0))
    auto = Teacher(TrailConfig(chase_autothrottle=True)).act(_steady_trail(TrailConfig(), 40.0))
    assert fixed[0] < -0.1  # nz below 1 g: a push to descend
    np.testing.assert_allclose(auto, 0.0, atol=1e-3)


def test_the_guide_flies_the_law_it_names():
    """With the autothrottle, guide=fixed_throttle centres the samples on the fixed-throttle
    teacher's plan and guide=task on the task's own teacher's: the two plans differ for a chase
    that is slow at the cone point, where the two laws do."""
    task = replace(SHORT, chase_autothrottle=True)
    plans = {}
    for guide in ("fixed_throttle", "task"):
        planner = Planner(task, replace(FAST, guide=guide))
        assert planner.guide.config.chase_autothrottle is (guide == "task")
        env = TrailEnv(task)
        _, info = env.reset(seed=3)
        planner.reset(env.plan, env.lead_ic, 3)
        plans[guide] = planner._fly_teacher({**info, **_steady_trail(task, 40.0)}, 0)
    assert not np.allclose(plans["fixed_throttle"], plans["task"])
