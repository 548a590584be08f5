"""Stage `evaluate`'s tables: test metrics, closed-loop flights and their explanations, H5 (data/README.md)."""

from __future__ import annotations

from aircraft.trail_env import ACTION_NAMES, OBSERVATION_NAMES, STATE_NAMES
from ccwnet import HEADS
from ccwnet.references import DIAGNOSTICS
from pipeline.concepts import SPEC
from pipeline.config import REGIMES
from pipeline.infra.artifacts import Column, Schema
from pipeline.tables.shared import EXPERT_RUN, FLIGHT_COLUMNS

__all__ = [
    "CF_EXPLAINED_SCHEMA",
    "CF_SENSITIVITY_SCHEMA",
    "CF_SKIPS",
    "CLOSED_LOOP_SCHEMA",
    "COUNTERFACTUALS_SCHEMA",
    "FLIGHTS_SCHEMA",
    "INTERVENTIONS_SCHEMA",
    "METRICS_SCHEMA",
    "POSITION_COLUMNS",
    "RUN_KEY_COLUMNS",
]

RUN_KEY_COLUMNS = (
    Column(
        "head",
        "string",
        "cbm, capsule or attention ('expert' for the frozen expert)",
        values=(*HEADS, EXPERT_RUN.head),
    ),
    Column(
        "regime",
        "string",
        "baseline or causal ('expert' for the frozen expert)",
        values=(*REGIMES, EXPERT_RUN.regime),
    ),
    Column("seed", "int64", "run seed (-1 for the frozen expert)"),
)
METRICS_SCHEMA = Schema(
    "eval/metrics",
    (
        *RUN_KEY_COLUMNS,
        Column("mse", "float64", "test imitation MSE"),
        *(
            Column(f"acc_{a}_{b}", "float64", f"test accuracy, {a}/{b}, rows where it is labelled")
            for a, b in SPEC.pairs
        ),
        *(
            Column(f"acc_all_{a}_{b}", "float64", f"test accuracy, {a}/{b}, all rows (sign rule)")
            for a, b in SPEC.pairs
        ),
        Column("alignment", "float64", "test mean active cos(Da_j, IE_j)"),
        *(
            Column(f"cos_{n}", "float64", f"test cos for {n} where active", True)
            for n in SPEC.names
        ),
        Column("phi_mu", "float64", "test mean interaction share"),
        *(Column(d, "float64", f"overlap diagnostic {d}", True) for d in DIAGNOSTICS),
        Column(
            "cf_agreement",
            "float64",
            "H6: mean cos(Da_j, Δa_true) over the concept counterfactuals made",
            True,
        ),
        Column(
            "cf_target_agreement",
            "float64",
            "H6: mean cos(IE_j, Δa_true): the run's alignment targets against the expert",
            True,
        ),
        Column(
            "cf_response_agreement",
            "float64",
            "H6: mean cos of the wrapper's own response to cf_x with Δa_true",
            True,
        ),
    ),
    target="evaluate",
    nonempty=True,
    key=("head", "regime", "seed"),
)
CLOSED_LOOP_SCHEMA = Schema(
    "eval/closed_loop",
    (
        *RUN_KEY_COLUMNS,
        Column("flight_seed", "int64", "held-out env seed"),
        *FLIGHT_COLUMNS,
    ),
    target="evaluate",
    nonempty=True,
    key=("head", "regime", "seed", "flight_seed"),
)
POSITION_COLUMNS = tuple(f"{who}_pos_{a}" for who in ("lead", "chase") for a in "ned")
FLIGHTS_SCHEMA = Schema(
    "eval/flights",
    (
        *RUN_KEY_COLUMNS,
        Column("flight_seed", "int64", "held-out env seed"),
        Column("step", "int64", "agent step within the flight, from 0"),
        Column("t_s", "float64", "time since reset, s"),
        *(Column(c, "float64", f"{c.split('_')[0]} position, NED ft") for c in POSITION_COLUMNS),
        Column("range_ft", "float64", "range chase-lead, ft"),
        Column("aspect_deg", "float64", "aspect off the lead's tail, deg"),
        Column("in_cone", "bool", "inside the extended-trail cone (False = a cone violation)"),
        *(Column(f"a_{n}", "float32", f"action flown by the wrapper, {n}") for n in ACTION_NAMES),
        Column("pursuit_angle_deg", "float64", "pursuit angle (as in labels.parquet)"),
        Column("flight_path_deg", "float64", "chase flight-path angle (as in labels.parquet)"),
        Column("concept_lead", "bool", "geometric label: Lead (True) or Lag"),
        Column("concept_climb", "bool", "geometric label: Climb (True) or Dive"),
        Column("labelled_lead", "bool", "the Lead/Lag pair is labelled at this step"),
        Column("labelled_climb", "bool", "the Climb/Dive pair is labelled (outside the deadband)"),
        *(
            Column(f"score_{p}", "float64", f"wrapper's score of {p}: > 0 = first")
            for p in SPEC.pair_names
        ),
        *(
            Column(f"len_{n}", "float64", f"|c_{n}|, the concept vector's length")
            for n in SPEC.names
        ),
        *(
            Column(f"da_{n}_{a}", "float64", f"local effect Da_{n} on {a}")
            for n in SPEC.names
            for a in ACTION_NAMES
        ),
        *(
            Column(f"ie_{n}_{a}", "float64", f"interventional IE_{n} on {a} (0 if {n} inactive)")
            for n in SPEC.names
            for a in ACTION_NAMES
        ),
        *(
            Column(f"cos_{n}", "float64", f"cos(Da_{n}, IE_{n}); NaN where {n} is inactive", True)
            for n in SPEC.names
        ),
        Column("phi_mu", "float64", "interaction share of the step"),
    ),
    target="evaluate",
    key=("head", "regime", "seed", "flight_seed", "step"),
)

INTERVENTIONS_SCHEMA = Schema(
    "eval/interventions",
    (
        *RUN_KEY_COLUMNS,
        Column("case", "int64", "the case's index: the same case for every run"),
        Column("flight_seed", "int64", "held-out env seed"),
        Column("step", "int64", "t0 as an agent step"),
        Column("t0_s", "float64", "t0, s since reset"),
        Column("pair", "string", "the concept pair swapped", values=SPEC.pair_names),
        Column(
            "from_concept",
            "string",
            "the pair's concept at t0 in the factual flight",
            values=SPEC.names,
        ),
        Column("to_concept", "string", "the concept it is swapped to", values=SPEC.names),
        *(
            Column(f"dy_{a}", "float64", f"what-if minus factual action at t0, {a}")
            for a in ACTION_NAMES
        ),
        *(
            Column(
                f"pred_ie_{a}",
                "float64",
                f"-IE of from_concept at t0, {a}: the data's prediction of dy",
            )
            for a in ACTION_NAMES
        ),
        *(
            Column(
                f"pred_da_{a}",
                "float64",
                f"-Da of from_concept at t0, {a}: the wrapper's explanation's prediction of dy",
            )
            for a in ACTION_NAMES
        ),
        Column("cos_ie", "float64", "cos(dy, -IE)"),
        Column("cos_da", "float64", "cos(dy, -Da): H5 at the action level"),
        Column("sign_ie", "float64", "share of action channels where sign(dy) = sign(-IE)"),
        Column("sign_da", "float64", "share of action channels where sign(dy) = sign(-Da)"),
        Column(
            "d_range_ft",
            "float64",
            "what-if minus factual range at the window's end, ft; NaN if the what-if ended early",
            True,
        ),
        Column(
            "d_alt_ft",
            "float64",
            "what-if minus factual altitude at the window's end, ft; "
            "NaN if the what-if ended early",
            True,
        ),
        Column(
            "expected",
            "string",
            "what to_concept should do: range closes (Lead), range "
            "opens (Lag), ends higher (Climb), ends lower (Dive)",
        ),
        Column(
            "outcome_agrees",
            "float64",
            "1 if the flown outcome has the expected sign, else "
            "0; NaN if the what-if ended early: H5 at the outcome level",
            True,
        ),
        Column("swapped_steps", "int64", "steps of the window flown under the swap"),
        Column("already_steps", "int64", "of them, steps the geometry already labelled to_concept"),
    ),
    target="evaluate",
)

CF_SKIPS = (
    "beyond_rotation_limit",
    "lead_along_line_of_sight",
    "window_narrower_than_margin",
    "within_margin_of_level",
    "vertical_velocity",
    "label_did_not_flip",
)
"""Why a step has no counterfactual for a pair (counted in eval/counterfactuals.parquet's
`skipped`, never dropped): the rotation that would flip it passes the limit; Lead/Lag with
the lead flying along the line of sight (no across direction); a Lead window narrower than
twice the margin; Climb/Dive within the margin of level flight, or a vertical velocity; the
rule's own labels of the edited state not flipped."""

COUNTERFACTUALS_SCHEMA = Schema(
    "eval/counterfactuals",
    (
        Column("episode", "int64", "episode index (as in rollouts.parquet), a test-split episode"),
        Column("step", "int64", "agent step within the episode"),
        Column("pair", "string", "the concept pair flipped", values=SPEC.pair_names),
        Column(
            "concept", "string", "the pair's concept at the step, as labelled", values=SPEC.names
        ),
        Column(
            "skipped",
            "string",
            "'' for a counterfactual made, else why none was (pipeline.flying.counterfactuals)",
            values=("", *CF_SKIPS),
        ),
        Column("turn_deg", "float64", "the rotation of the chase's velocity and attitude", True),
        Column("other_moved", "bool", "the edit moved the other pair's label too"),
        *(
            Column(f"cf_chase_{s}", "float64", f"the edited chase state, {s}", True)
            for s in STATE_NAMES
        ),
        *(
            Column(f"cf_x_{n}", "float32", f"the edited state as the env observes it, {n}", True)
            for n in OBSERVATION_NAMES
        ),
        *(Column(f"y_{a}", "float32", f"the expert's action as logged, {a}") for a in ACTION_NAMES),
        *(
            Column(f"cf_y_{a}", "float32", f"the expert's action on cf_x, {a}", True)
            for a in ACTION_NAMES
        ),
        *(
            Column(
                f"truth_{a}",
                "float64",
                f"the expert's action on the step's observation minus on cf_x, {a}",
                True,
            )
            for a in ACTION_NAMES
        ),
        *(
            Column(f"{e}_{a}", "float64", f"the {e} estimate of truth_{a} from logged rows", True)
            for e in ("ie", "naive", "reg")
            for a in ACTION_NAMES
        ),
    ),
    target="evaluate",
    key=("episode", "step", "pair"),
)

CF_EXPLAINED_SCHEMA = Schema(
    "eval/cf_explained",
    (
        *RUN_KEY_COLUMNS,
        Column("episode", "int64", "the counterfactual's test step (eval/counterfactuals.parquet)"),
        Column("step", "int64", "agent step within the episode"),
        Column("pair", "string", "the concept pair flipped", values=SPEC.pair_names),
        Column(
            "concept", "string", "the concept the pair had: the one explained", values=SPEC.names
        ),
        Column(
            "cos_da",
            "float64",
            "cos(Da_j, Δa_true): the run's explanation against the expert",
            True,
        ),
        Column("cos_ie", "float64", "cos(IE_j, Δa_true): its IE_j target against the expert", True),
        Column(
            "cos_response",
            "float64",
            "cos(wrapper's action minus its action on cf_x, Δa_true): its own response",
            True,
        ),
    ),
    target="evaluate",
    key=("head", "regime", "seed", "episode", "step", "pair"),
)

CF_SENSITIVITY_SCHEMA = Schema(
    "eval/cf_sensitivity",
    (
        Column("variant", "string", "all, without_<covariate> or with_<covariate>"),
        Column("covariate", "string", "the covariate left out or added ('' for all)"),
        Column("concept", "string", "the concept the step's pair had", values=SPEC.names),
        Column("cos_mean", "float64", "mean cos(matching estimate, Δa_true)", True),
        Column("cos_sd", "float64", "its standard deviation over the counterfactuals", True),
        Column("n", "int64", "counterfactuals with a defined cosine"),
        Column("shift", "float64", "cos_mean minus the variant `all`'s", True),
    ),
    target="evaluate",
    key=("variant", "concept"),
)
