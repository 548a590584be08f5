"""The extended-trail env: API conformance, determinism, reset reuse, safety terminations."""

import math

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import aircraft
from aircraft import OBSERVATION_NAMES, SAFETY_NAMES, STATE_NAMES, TrailConfig, TrailEnv
from aircraft.f16 import F16, InitialCondition, TrimError


def _fly(env, actions, seed):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, *_ = env.step(a)
        out.append(obs)
    return np.array(out)


def test_check_env_and_registration():
    env = gymnasium.make(aircraft.ENV_ID)
    check_env(env.unwrapped, skip_render_check=True)
    u = env.unwrapped
    assert (u.sim_hz, u.agent_hz) == (120, 10)
    assert len(u.observation_names) == env.observation_space.shape[0] == len(OBSERVATION_NAMES)


def test_same_seed_same_actions_identical():
    actions = np.random.default_rng(0).uniform(-1, 1, (40, 2)).astype(np.float32)
    a = _fly(TrailEnv(), actions, seed=5)
    b = _fly(TrailEnv(), actions, seed=5)
    np.testing.assert_array_equal(a, b)
    c = _fly(TrailEnv(), actions, seed=6)
    assert not np.array_equal(a, c)


def _fly_logged(env, actions, seed):
    """Observations, rewards and reported geometry of one seeded flight."""
    obs, info = env.reset(seed=seed)
    log = [(obs.tolist(), 0.0, info["range_ft"], info["aspect_deg"])]
    for a in actions:
        obs, reward, _, _, info = env.step(a)
        log.append((obs.tolist(), reward, info["range_ft"], info["aspect_deg"]))
    return log


def test_reset_reuse_equals_fresh_env():
    actions = np.random.default_rng(1).uniform(-1, 1, (40, 2)).astype(np.float32)
    used = TrailEnv()
    for seed in (11, None, 7):  # a different, hard-flown history first
        _fly(used, np.ones((30, 2), dtype=np.float32), seed=seed)
    assert _fly_logged(used, actions, seed=3) == _fly_logged(TrailEnv(), actions, seed=3)


def test_reset_starts_inside_the_cone_and_info_is_complete():
    env = TrailEnv()
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        assert info["in_cone"], (seed, info["range_ft"], info["aspect_deg"])
        assert np.all(np.isfinite(obs)) and obs.dtype == np.float32
        assert np.all(np.abs(obs) < 5), dict(zip(OBSERVATION_NAMES, obs, strict=False))
    _, reward, terminated, truncated, info = env.step(np.zeros(2))
    assert {"range_ft", "aspect_deg", "in_cone", "safety", "lead", "chase", "cmd"} <= set(info)
    assert info["safety"].shape == (len(SAFETY_NAMES),)
    assert info["lead"].shape == info["chase"].shape == (len(aircraft.STATE_NAMES),)
    assert np.isfinite(reward) and not terminated and not truncated


def test_state_readout_matches_jsbsim_ned_velocity():
    env = TrailEnv()
    env.reset(seed=2)
    for _ in range(30):
        env.step(np.array([0.3, 0.2]))
    # At the frame's origin the episode frame is JSBSim's local NED.
    chase = env.chase
    state = chase.state(chase.local_frame())
    jsb = [chase.fdm[f"velocities/v-{d}-fps"] for d in ("north", "east", "down")]
    np.testing.assert_allclose(state.vel, jsb, atol=1e-6)
    euler = [chase.fdm[f"attitude/{a}-rad"] for a in ("phi", "theta", "psi")]
    np.testing.assert_allclose(state.euler, euler, atol=1e-9)
    # Position differences over one agent step agree with the velocity.
    p0, v0 = env.chase_state.pos, env.chase_state.vel
    env.step(np.zeros(2))
    v1 = env.chase_state.vel
    np.testing.assert_allclose((env.chase_state.pos - p0) * env.agent_hz, (v0 + v1) / 2, atol=2.0)


def test_truncation_after_the_episode():
    env = TrailEnv(TrailConfig(episode_s=2.0))
    env.reset(seed=0)
    for _ in range(19):
        assert not env.step(np.zeros(2))[3]
    _, _, terminated, truncated, info = env.step(np.zeros(2))
    assert truncated and not terminated and info["termination"] == "time_limit"


def test_ground_impact_ends_episode_with_reason():
    cfg = TrailConfig(lead_alt_ft=(2_000.0, 2_000.0), altitude_floor_ft=5_000.0)
    env = TrailEnv(cfg)
    env.reset(seed=0)
    for _ in range(cfg.max_steps):
        obs, reward, terminated, truncated, info = env.step(np.array([-1.0, 0.0]))  # push over
        if terminated or truncated:
            break
    assert terminated and info["termination"] == "ground" in aircraft.SAFETY_ENDS
    assert np.all(np.isfinite(obs)) and math.isfinite(reward)


def test_nonfinite_state_ends_episode_instead_of_raising():
    env = TrailEnv()
    env.reset(seed=0)
    env.chase.fdm["ap/nz-target-set"] = float("nan")
    env.chase.fdm["ap/k-nz"] = float("nan")
    obs, reward, terminated, _, info = env.step(np.zeros(2))
    env.nz_cmd = float("nan")  # what a diverged inner loop would leave behind
    for _ in range(50):
        if terminated:
            break
        obs, reward, terminated, _, info = env.step(np.zeros(2))
    assert terminated and info["termination"] == "nonfinite"
    assert np.all(np.isfinite(obs)) and math.isfinite(reward)


def test_stepping_an_ended_episode_asks_for_a_reset():
    env = TrailEnv(TrailConfig(episode_s=0.3))
    with pytest.raises(RuntimeError, match="no episode has started; call reset"):
        env.step(np.zeros(2))
    env.reset(seed=0)
    for _ in range(3):
        *_, truncated, info = env.step(np.zeros(2))
    assert truncated and info["termination"] == "time_limit"
    with pytest.raises(RuntimeError, match=r"the episode has ended \(time_limit\); call reset"):
        env.step(np.zeros(2))
    env.reset(seed=1)
    env.step(np.zeros(2))  # a reset starts a new episode


def test_bad_config_rejected():
    with pytest.raises(ValueError, match="sim_hz"):
        TrailConfig(sim_hz=100)


def test_untrimmable_condition_raises_trim_error():
    with pytest.raises(TrimError, match="trim failed at 45000 ft, 150 ft/s"):
        F16().reset(InitialCondition(alt_ft=45_000.0, vt_fps=150.0))


def test_docstring_tables_every_observation_with_its_unit_and_scale():
    from aircraft.trail_env import OBSERVATIONS

    rows = [
        line.split("|")[1:-1]
        for line in TrailEnv.__doc__.splitlines()
        if line.strip().startswith("| ") and line.count("|") == 6
    ]
    table = {}
    for cells in rows:
        index, names, unit, scale, _ = (c.strip() for c in cells)
        if index == "index":
            continue
        for name in names.split(", "):
            table[name] = (unit, float(scale))
    assert list(table) == list(OBSERVATION_NAMES)
    assert all(table[o.name] == (o.unit, o.scale) for o in OBSERVATIONS)


def test_observations_are_the_named_quantities_over_their_scales():
    from aircraft.trail_env import OBSERVATIONS

    env = TrailEnv()
    obs, info = env.reset(seed=4)
    for _ in range(15):
        obs, *_, info = env.step(np.array([0.6, -0.3], np.float32))
    value = {o.name: float(v) * o.scale for o, v in zip(OBSERVATIONS, obs, strict=True)}
    cone, chase = env.config.cone, dict(zip(aircraft.STATE_NAMES, info["chase"], strict=True))
    assert value["range"] + cone.center_range_ft == pytest.approx(info["range_ft"], abs=0.05)
    assert value["aspect"] + cone.center_aspect_deg == pytest.approx(info["aspect_deg"], abs=1e-3)
    assert value["altitude"] + 15_000.0 == pytest.approx(chase["alt_ft"], abs=0.5)
    assert value["speed"] + 600.0 == pytest.approx(chase["vt_fps"], abs=0.01)
    gamma = math.asin(-chase["vel_d"] / math.sqrt(sum(chase[f"vel_{a}"] ** 2 for a in "ned")))
    assert value["flight_path"] == pytest.approx(gamma, abs=2e-3)  # airspeed vs ground speed
    assert math.atan2(value["sin_bank"], value["cos_bank"]) == pytest.approx(chase["phi"], abs=1e-6)
    assert value["cmd_load_factor"] + 1.0 == pytest.approx(info["cmd"][0], abs=1e-6)
    assert value["cmd_roll_rate"] == pytest.approx(info["cmd"][1], abs=1e-6)
    rel = np.asarray(info["lead"][:3]) - np.asarray(info["chase"][:3])
    body = np.array([value[f"rel_pos_{a}"] for a in "xyz"])
    assert np.linalg.norm(body) == pytest.approx(np.linalg.norm(rel), abs=0.05)  # a rotation


def test_episode_ends_come_from_one_vocabulary():
    from aircraft import EPISODE_ENDS, SAFETY_ENDS, TASK_ENDS, TIME_LIMIT

    assert set(TASK_ENDS) | set(SAFETY_ENDS) == set(EPISODE_ENDS)
    assert not set(TASK_ENDS) & set(SAFETY_ENDS)
    assert TIME_LIMIT in TASK_ENDS and "lost_lead" in TASK_ENDS and "ground" in SAFETY_ENDS


def test_a_plan_in_reset_options_holds_for_that_episode_only():
    from aircraft.hand_plans import HAND_PLANS
    from aircraft.lead import parse_plan

    env = TrailEnv(TrailConfig(episode_s=2.0))
    env.reset(seed=4)
    drawn = env.plan
    env.reset(seed=4, options={"lead_plan": HAND_PLANS["long_steep_turns"]})
    assert env.plan == parse_plan(HAND_PLANS["long_steep_turns"]) != drawn
    env.reset(seed=4)
    assert env.plan == drawn


def test_safety_weights_price_each_soft_limit_term():
    """Reward = the unweighted reward minus sum_i w_i * max(safety_i, 0), whatever the w_i."""
    config = TrailConfig(episode_s=3.0, altitude_floor_ft=30_000.0)  # floor violated at once
    actions = np.zeros((10, 2), np.float32)
    flights = {}
    for weights in ((0.0, 0.0, 0.0, 0.0), (3.0, 0.5, 2.0, 7.0)):
        env = TrailEnv(config)
        env.set_safety_weights(weights)
        env.reset(seed=2)
        rows = [env.step(a) for a in actions]
        flights[weights] = [(r[1], r[4]["safety"]) for r in rows]
    for (r0, s0), (r1, s1) in zip(*flights.values(), strict=True):
        np.testing.assert_array_equal(s0, s1)
        expected = r0 - float(np.dot((3.0, 0.5, 2.0, 7.0), np.maximum(s0, 0.0)))
        assert r1 == pytest.approx(expected, abs=1e-9)
    assert any(s[0] > 0 for _, s in flights[(0.0, 0.0, 0.0, 0.0)])
    with pytest.raises(ValueError, match="safety weights"):
        TrailEnv(config).set_safety_weights((1.0, -1.0, 0.0, 0.0))
    assert np.all(TrailEnv(config).safety_weights == config.w_safety)


def test_geodetic_info_is_jsbsims_own_position_and_attitude_in_degrees_and_metres():
    env = TrailEnv()
    env.reset(seed=3)
    for _ in range(20):
        _, _, _, _, info = env.step(np.array([0.4, 0.3]))
    assert aircraft.GEODETIC_NAMES == (
        "lon_deg",
        "lat_deg",
        "alt_m",
        "roll_deg",
        "pitch_deg",
        "yaw_deg",
    )
    for name, f16 in (("lead", env.lead), ("chase", env.chase)):
        fdm, geo = f16.fdm, info[f"{name}_geodetic"]
        expect = [
            fdm["position/long-gc-deg"],
            fdm["position/lat-geod-deg"],
            fdm["position/h-sl-meters"],
            fdm["attitude/phi-deg"],
            fdm["attitude/theta-deg"],
            fdm["attitude/psi-deg"] % 360.0,
        ]
        np.testing.assert_allclose(geo, expect, rtol=0, atol=1e-6)
        assert geo[2] == pytest.approx(info[name][STATE_NAMES.index("alt_ft")] * 0.3048)
