"""Concept counterfactuals (H6's truth): hand-built geometries with known edits, the env's own
observation of a logged state, a linear expert with a closed-form answer, and the estimators on
a synthetic causal model with a known effect."""

import math

import numpy as np
import pytest

from aircraft.f16 import AircraftState
from aircraft.frames import euler_to_dcm
from aircraft.geometry import aspect_deg, flight_path_deg, nose_vector, pursuit_angle_deg
from pipeline.concepts import treatment_of
from pipeline.flying.counterfactuals import Step, flip, state_vector
from pipeline.flying.expert_effects import Pool, cosines, estimates

MARGIN, LIMIT = 1.0, 45.0


def _aircraft(pos, euler, speed=700.0, alpha=0.06, beta=0.0) -> AircraftState:
    """An aircraft whose velocity is `speed` at angle of attack alpha and sideslip beta."""
    dcm = euler_to_dcm(*euler)
    body = speed * np.array(
        (math.cos(alpha) * math.cos(beta), math.sin(beta), math.sin(alpha) * math.cos(beta))
    )
    return AircraftState(
        np.array(pos, float),
        dcm @ body,
        np.array(euler, float),
        15_000.0 - pos[2],
        speed,
        1.0,
        0.1,
        alpha,
        0.0,
        dcm,
    )


def _geometry(chase_psi: float, chase_theta: float = 0.08) -> Step:
    lead = _aircraft((3000.0, 600.0, -100.0), (0.0, 0.02, 0.3), alpha=0.04)
    chase = _aircraft((0.0, 0.0, 0.0), (0.2, chase_theta, chase_psi), beta=0.01)
    return Step(lead, chase, 1.0, (1.5, 0.0))


def _pursuit(step: Step) -> float:
    L, C = step.lead, step.chase
    return float(pursuit_angle_deg(L.pos, L.vel, C.pos, nose_vector(*C.euler)))


def _held(before: Step, after: Step) -> None:
    """Positions, speed, the lead and everything else held; the body-axis velocity kept."""
    b, a = before.chase, after.chase
    assert np.array_equal(b.pos, a.pos) and after.lead is before.lead
    assert abs(np.linalg.norm(a.vel) - np.linalg.norm(b.vel)) < 1e-9
    np.testing.assert_allclose(a.body_to_frame.T @ a.vel, b.body_to_frame.T @ b.vel, atol=1e-9)
    assert (a.alt_ft, a.vt_fps, a.nz, a.p_rps, a.alpha_rad) == (
        b.alt_ft,
        b.vt_fps,
        b.nz,
        b.p_rps,
        b.alpha_rad,
    )
    assert (after.prev_aspect, after.targets) == (before.prev_aspect, before.targets)


def _lead_flag(step: Step, rule: str = "track") -> bool:
    L, C = step.lead, step.chase
    aspect = np.array([aspect_deg(L.pos, L.vel, C.pos)])
    return bool(treatment_of(state_vector(L), state_vector(C), aspect, rule)[0, 0])


@pytest.mark.parametrize("rule", ["track", "line_of_sight"])
def test_lead_and_lag_flip_by_the_rule_to_the_margin_past_the_nearer_edge(rule):
    los_bearing = math.atan2(600.0, 3000.0)
    aspect = None
    for offset_deg in (-12.0, -0.5, 3.0, 9.0, 30.0):
        step = _geometry(los_bearing + math.radians(offset_deg))
        L, C = step.lead, step.chase
        aspect = float(aspect_deg(L.pos, L.vel, C.pos))
        before = _pursuit(step)
        edit = flip(step, 0, rule, 0.5, MARGIN, LIMIT)
        assert edit.skipped == "", (offset_deg, edit)
        after = _pursuit(edit.step)
        window = (0.0, aspect if rule == "track" else math.inf)
        if window[0] < before < window[1]:  # Lead: to the nearer edge, the margin outside
            targets = [-MARGIN] + ([aspect + MARGIN] if rule == "track" else [])
        else:
            targets = [MARGIN if before <= 0 else aspect - MARGIN]
        target = min(targets, key=lambda t: abs(t - before))
        assert after == pytest.approx(target, abs=1e-6)
        assert edit.angle_deg == pytest.approx(target - before, abs=1e-9)
        assert _lead_flag(edit.step, rule) != _lead_flag(step, rule)
        _held(step, edit.step)
    assert aspect is not None and 0.0 < aspect < 180.0


def test_climb_and_dive_mirror_the_flight_path_angle():
    for theta in (0.15, -0.12):
        step = _geometry(0.25, chase_theta=theta)
        gamma = float(flight_path_deg(step.chase.vel))
        edit = flip(step, 1, "track", 0.5, MARGIN, LIMIT)
        assert edit.skipped == "" and edit.angle_deg == pytest.approx(2 * gamma)
        assert float(flight_path_deg(edit.step.chase.vel)) == pytest.approx(-gamma, abs=1e-9)
        _held(step, edit.step)
    level = _geometry(0.25, chase_theta=0.06 + 0.004)  # gamma ~ 0.2 deg: within the margin
    assert flip(level, 1, "track", 0.5, MARGIN, LIMIT).skipped == "within_margin_of_level"
    steep = _geometry(0.25, chase_theta=0.6)  # gamma ~ 31 deg: a 62 deg turn
    assert flip(steep, 1, "track", 0.5, MARGIN, LIMIT).skipped == "beyond_rotation_limit"
    behind = _geometry(math.atan2(600.0, 3000.0) + math.radians(120.0))
    assert flip(behind, 0, "track", 0.5, MARGIN, LIMIT).skipped == "beyond_rotation_limit"


@pytest.fixture(scope="module")
def logged(smoke):
    from pipeline.flying.counterfactuals import with_prev_aspect
    from pipeline.tables.rollouts import read_rollouts

    return with_prev_aspect(read_rollouts(smoke / "rollouts.parquet"))


def test_an_unedited_logged_step_is_observed_as_logged_bit_for_bit(smoke, logged):
    from aircraft.trail_env import OBSERVATION_NAMES
    from pipeline.flying.counterfactuals import observe_step, states_of
    from pipeline.infra.provenance import read_profile

    env = read_profile(smoke / "expert" / "config.json", "expert").env
    observed = np.stack([observe_step(s, env) for s in states_of(logged)])
    logged_x = logged[[f"x_{n}" for n in OBSERVATION_NAMES]].to_numpy()
    assert observed.dtype == np.float32 and np.array_equal(observed, logged_x)


class _LinearExpert:
    """A stand-in expert, a = W x: its answer to a counterfactual is W (x - x_cf)."""

    def __init__(self, width: int):
        self.weights = np.random.default_rng(3).normal(size=(2, width)).astype(np.float32)

    def act(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, np.float32) @ self.weights.T


def test_the_table_holds_each_edit_its_observation_and_the_experts_answer(smoke):
    from aircraft.trail_env import OBSERVATION_NAMES
    from pipeline.flying.concept_truth import counterfactual_table
    from pipeline.profiles import get_profile
    from pipeline.stages.evaluate import resolve
    from pipeline.tables.evaluate import COUNTERFACTUALS_SCHEMA
    from pipeline.tables.rollouts import read_rollouts

    profile, _ = resolve(get_profile("smoke"), smoke)
    expert = _LinearExpert(len(OBSERVATION_NAMES))
    table = counterfactual_table(profile, smoke, expert)
    COUNTERFACTUALS_SCHEMA.check(table, "table")
    made = table[table["skipped"] == ""]
    assert len(made) > 0.8 * len(table) and set(made["pair"]) == {"Lead_Lag", "Climb_Dive"}
    rows = read_rollouts(smoke / "rollouts.parquet").set_index(["episode", "step"])
    x = rows.loc[list(zip(made["episode"], made["step"], strict=True))]
    x = x[[f"x_{n}" for n in OBSERVATION_NAMES]].to_numpy(np.float32)
    cf_x = made[[f"cf_x_{n}" for n in OBSERVATION_NAMES]].to_numpy(np.float32)
    closed_form = (x.astype(np.float64) - cf_x) @ expert.weights.T.astype(np.float64)
    truth = made[["truth_pitch", "truth_roll"]].to_numpy()
    np.testing.assert_allclose(truth, closed_form, atol=1e-4)
    np.testing.assert_allclose(made[["cf_y_pitch", "cf_y_roll"]], expert.act(cf_x), rtol=1e-6)
    skipped = table[table["skipped"] != ""]
    assert skipped[["truth_pitch", "cf_x_range"]].isna().all().all()
    # Every edit flips its own pair, observed from the state it records: positions held.
    for col in ("pos_n", "pos_e", "pos_d", "alt_ft", "vt_fps"):
        original = rows.loc[list(zip(made["episode"], made["step"], strict=True)), f"chase_{col}"]
        np.testing.assert_array_equal(made[f"cf_chase_{col}"].to_numpy(), original.to_numpy())


def test_matching_and_regression_recover_a_known_effect_where_the_naive_contrast_is_biased():
    """y = x b + tau t + noise, with treatment made likelier by x[0] (a measured confounder):
    the flipped-minus-as-is effect is tau for treated rows and -tau for the others."""
    rng = np.random.default_rng(0)
    n, tau = 6000, np.array([0.3, -0.2])
    x = rng.normal(size=(n, 3)).astype(np.float32)
    treated = rng.random(n) < 1 / (1 + np.exp(-2.5 * x[:, 0]))
    other = rng.random(n) < 0.5
    b = np.array([[1.0, 0.5], [0.2, -0.3], [0.0, 0.4]])
    y = x @ b + np.outer(treated, tau) + 0.01 * rng.normal(size=(n, 2))
    treatment = np.stack([treated, other], axis=1)
    pool = Pool(x[:4000], treatment[:4000], y[:4000])
    got = estimates(pool, x[4000:], treatment[4000:], y[4000:], 0, (1.5, 0.25, 32, 0))
    truth = np.where(treated[4000:, None], tau, -tau)
    error = {k: np.abs(v - truth).mean() for k, v in got.items()}
    assert error["reg"] < 0.02 and error["ie"] < error["naive"] / 2, error
    assert np.nanmean(cosines(got["ie"], truth)) > 0.8 > np.nanmean(cosines(got["naive"], truth))


def test_leaving_a_confounder_out_of_the_matching_shows_the_bias_it_should():
    """A confounder x0 drives both the treatment and the action: matched on it, the estimate
    finds the effect; with x0 left out, it absorbs x0's own effect on the action."""
    from pipeline.flying.expert_effects import matched

    rng = np.random.default_rng(1)
    n, tau = 8000, np.array([0.25, 0.1])
    x = rng.normal(size=(n, 2)).astype(np.float32)
    treated = rng.random(n) < 1 / (1 + np.exp(-3.0 * x[:, 0]))
    y = np.outer(x[:, 0], [1.0, 0.5]) + np.outer(treated, tau) + 0.01 * rng.normal(size=(n, 2))
    treatment = np.stack([treated, rng.random(n) < 0.5], axis=1)
    pool = Pool(x[:5000], treatment[:5000], y[:5000])
    query = slice(5000, None)
    truth = np.where(treated[query, None], tau, -tau)
    settings = (1.5, 0.25, 32, 0)
    full = matched(pool, x[query], treatment[query], y[query], 0, settings)
    blind = pool._replace(x=np.ascontiguousarray(pool.x[:, 1:]))
    left_out = matched(blind, x[query][:, 1:], treatment[query], y[query], 0, settings)
    err_full, err_blind = np.abs(full - truth).mean(), np.abs(left_out - truth).mean()
    assert err_blind > 4 * err_full and err_blind > 0.5, (err_full, err_blind)


def test_h6_reaches_the_metrics_the_report_and_the_debrief(smoke):
    from pipeline.infra.artifacts import read_table
    from pipeline.tables.evaluate import (
        CF_EXPLAINED_SCHEMA,
        CF_SENSITIVITY_SCHEMA,
        COUNTERFACTUALS_SCHEMA,
        METRICS_SCHEMA,
    )

    truths = read_table(smoke / "eval" / "counterfactuals.parquet", COUNTERFACTUALS_SCHEMA)
    made = truths[truths["skipped"] == ""]
    explained = read_table(smoke / "eval" / "cf_explained.parquet", CF_EXPLAINED_SCHEMA)
    metrics = read_table(smoke / "eval" / "metrics.parquet", METRICS_SCHEMA)
    assert len(explained) == len(made) * len(metrics)
    for run in metrics.itertuples():
        mine = explained[(explained["head"] == run.head) & (explained["regime"] == run.regime)]
        assert run.cf_agreement == pytest.approx(mine["cos_da"].mean())
    leaning = read_table(smoke / "eval" / "cf_sensitivity.parquet", CF_SENSITIVITY_SCHEMA)
    assert set(leaning["variant"]) >= {"all", "without_rel_pos_x", "with_lead_theta"}
    assert (leaning.loc[leaning["variant"] == "all", "shift"] == 0).all()
    text = (smoke / "report" / "REPORT.md").read_text()
    assert "## H6: explanations against the expert's own counterfactuals" in text
    assert "- **H6** (beyond the paper)" in text and "![h6](h6.png)" in text
    assert "Matching beats the naive contrast" in text or "Matching does **not** beat" in text
