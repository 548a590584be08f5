"""The report's numbers: each table as summary rows (mean, interval, paired test)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pandas as pd

from aircraft.trail_env import ACTION_NAMES, SAFETY_ENDS
from pipeline.concepts import SPEC
from pipeline.config import Profile
from pipeline.flying.expert_effects import ESTIMATORS, cosines, sign_agreement
from pipeline.reporting.stats import Estimate, mean_ci, paired
from pipeline.tables.report import SUMMARY_SCHEMA

__all__ = [
    "H5_METRICS",
    "H6_METRICS",
    "TABLE3",
    "TABLE4",
    "Inputs",
    "closed_loop_table",
    "estimate",
    "explained_table",
    "h5_table",
    "h6_table",
    "summarize",
    "table3",
    "table4",
    "unsafe_share",
]


TABLE3 = (
    ("mse", "test MSE", 4),
    ("acc_Lead_Lag", "Acc-LL", 3),
    ("acc_Climb_Dive", "Acc-CD", 3),
    ("acc_all_Climb_Dive", "Acc-CD all rows", 3),
    ("alignment", "alignment", 3),
)
"""(metrics column, label, decimals) of Table 3's columns: Acc-CD on the rows where Climb/Dive is
labelled (outside the level-flight deadband), and on all rows against the sign of the angle."""


TABLE4 = (
    ("coverage", 3),
    ("accepts_per_sample", 1),
    ("accepts_fraction", 3),
    ("ess", 1),
    ("fallback_rate", 4),
    ("dist_min", 4),
    ("dist_median", 3),
    ("dist_p90", 3),
)
"""(metrics column, decimals) of Table 4: accepts as a count and as a fraction of the target
group (the paper's), the fallback rate shown in percent as the paper does."""


class Inputs(NamedTuple):
    """Every table the report reads."""

    metrics: pd.DataFrame
    loop: pd.DataFrame
    flights: pd.DataFrame
    runs: pd.DataFrame
    histories: pd.DataFrame
    expert_eval: pd.DataFrame
    balance: pd.DataFrame
    timings: pd.DataFrame
    evaluated: Profile
    """The profile as the evaluate stage ran it (eval/config.json): the task the flights flew."""
    cases: pd.DataFrame
    """H5's intervention cases (eval/interventions.parquet)."""
    truths: pd.DataFrame
    """H6's concept counterfactuals (eval/counterfactuals.parquet)."""
    explained: pd.DataFrame
    """Every run's explanation of each counterfactual (eval/cf_explained.parquet)."""
    leaning: pd.DataFrame
    """The matching estimate as its covariates change (eval/cf_sensitivity.parquet)."""


def _row(table: str, head: str, row: str, metric: str, est: Estimate) -> dict:
    return {
        "table": table,
        "head": head,
        "row": row,
        "metric": metric,
        "mean": est.mean,
        "low": est.low,
        "high": est.high,
        "n": est.n,
        "p": est.p,
    }


def _by_seed(metrics: pd.DataFrame, table: str, columns: list[str], alpha: float) -> pd.DataFrame:
    """Per head and metrics column: baseline and causal means over seeds, and the paired
    causal - baseline delta."""
    rows = []
    for head in dict.fromkeys(metrics["head"]):
        part = metrics[metrics["head"] == head]
        both = part[part["regime"] == "baseline"].merge(
            part[part["regime"] == "causal"], on="seed", suffixes=("_b", "_c")
        )
        for metric in columns:
            for regime in ("baseline", "causal"):
                values = part.loc[part["regime"] == regime, metric].dropna()
                rows.append(_row(table, head, regime, metric, mean_ci(values, alpha)))
            pairs = both[[f"{metric}_c", f"{metric}_b"]].dropna()
            est = paired(pairs[f"{metric}_c"], pairs[f"{metric}_b"], alpha)
            rows.append(_row(table, head, "delta", metric, est))
    return pd.DataFrame(rows, columns=SUMMARY_SCHEMA.names)


def table3(metrics: pd.DataFrame, alpha: float) -> pd.DataFrame:
    """Per head: baseline and causal means over seeds, and the paired causal - baseline delta."""
    return _by_seed(metrics, "table3", [m for m, _, _ in TABLE3], alpha)


H6_METRICS = (
    ("cf_agreement", "cos(Δâ_j, Δa_true)", 3),
    ("cf_target_agreement", "cos(IE_j, Δa_true)", 3),
    ("cf_response_agreement", "response cos", 3),
)
"""H6's metrics (eval/metrics.parquet columns), their labels and digits."""


def h6_table(metrics: pd.DataFrame, truths: pd.DataFrame, alpha: float) -> pd.DataFrame:
    """H6: each run's explanations against the expert's counterfactuals (per head, by seed),
    and each estimate of the expert's answer against it (per concept, over counterfactuals:
    head `expert`, row the estimator, metric cos_<concept> or sign_<concept>)."""
    made = truths[truths["skipped"] == ""]
    if made.empty:
        return pd.DataFrame(columns=SUMMARY_SCHEMA.names)
    rows = [_by_seed(metrics, "h6", [m for m, _, _ in H6_METRICS], alpha)]
    truth = made[[f"truth_{a}" for a in ACTION_NAMES]].to_numpy()
    for estimator in ESTIMATORS:
        guess = made[[f"{estimator}_{a}" for a in ACTION_NAMES]].to_numpy()
        per_row = pd.DataFrame(
            {"cos": cosines(guess, truth), "sign": sign_agreement(guess, truth)}
        ).assign(concept=made["concept"].to_numpy())
        found = []
        for concept, g in per_row.groupby("concept", sort=False):
            for kind in ("cos", "sign"):
                est = mean_ci(g[kind].dropna(), alpha)
                found.append(_row("h6_estimators", "expert", estimator, f"{kind}_{concept}", est))
        rows.append(pd.DataFrame(found, columns=SUMMARY_SCHEMA.names))
    return pd.concat(rows, ignore_index=True)


def table4(metrics: pd.DataFrame, alpha: float) -> pd.DataFrame:
    """Overlap diagnostics per head and regime, means over seeds."""
    rows = []
    for (head, regime), g in metrics.groupby(["head", "regime"], sort=False):
        for metric, _ in TABLE4:
            rows.append(_row("table4", head, regime, metric, mean_ci(g[metric].dropna(), alpha)))
    return pd.DataFrame(rows)


def _per_flight(loop: pd.DataFrame, head: str, regime: str, col: str) -> pd.Series:
    """The policy's value per flight seed, averaged over run seeds."""
    part = loop[(loop["head"] == head) & (loop["regime"] == regime)]
    return part.groupby("flight_seed")[col].mean()


def closed_loop_table(loop: pd.DataFrame, alpha: float) -> pd.DataFrame:
    """In-cone fraction per policy (over flights) and its paired difference from the expert."""
    rows = []
    expert = _per_flight(loop, "expert", "expert", "in_cone")
    rows.append(_row("closed_loop", "expert", "expert", "in_cone", mean_ci(expert, alpha)))
    for (head, regime), _ in loop[loop["head"] != "expert"].groupby(["head", "regime"], sort=False):
        mine = _per_flight(loop, head, regime, "in_cone")
        rows.append(_row("closed_loop", head, regime, "in_cone", mean_ci(mine, alpha)))
        both = pd.concat([mine, expert], axis=1, join="inner")
        est = paired(both.iloc[:, 0], both.iloc[:, 1], alpha)
        rows.append(_row("closed_loop", head, f"delta_expert_{regime}", "in_cone", est))
    return pd.DataFrame(rows)


def explained_table(flights: pd.DataFrame, alpha: float) -> pd.DataFrame:
    """On the flown steps: concept accuracy against geometry and mean active alignment."""
    rows = []
    for (head, regime), g in flights.groupby(["head", "regime"], sort=False):
        acc_ll = ((g["score_Lead_Lag"] > 0) == g["concept_lead"]).mean()
        labelled = g["labelled_climb"].to_numpy()
        acc_cd = ((g["score_Climb_Dive"] > 0) == g["concept_climb"])[labelled].mean()
        cos = g[[f"cos_{n}" for n in SPEC.names]].to_numpy()
        values = {
            "acc_Lead_Lag": acc_ll,
            "acc_Climb_Dive": acc_cd,
            "alignment": np.nanmean(cos),
            "phi_mu": g["phi_mu"].mean(),
        }
        for metric, value in values.items():
            rows.append(
                _row(
                    "explained",
                    head,
                    regime,
                    metric,
                    Estimate(float(value), math.nan, math.nan, len(g)),
                )
            )
    return pd.DataFrame(rows)


H5_METRICS = (
    ("cos_da", "cos(dy, -Δâ)", 3),
    ("sign_da", "sign agreement, Δâ", 3),
    ("cos_ie", "cos(dy, -IE)", 3),
    ("outcome_agrees", "outcome agrees", 3),
)
"""H5's metrics (eval/interventions.parquet columns), their labels and digits."""


def h5_table(cases: pd.DataFrame, alpha: float) -> pd.DataFrame:
    """Per head: baseline and causal means over cases, and causal - baseline paired by case
    (the same flight, t0 and pair for both regimes of a run seed)."""
    rows = []
    for head, g in cases.groupby("head", sort=False):
        for metric, _, _ in H5_METRICS:
            for regime, r in g.groupby("regime", sort=False):
                rows.append(_row("h5", head, regime, metric, mean_ci(r[metric].dropna(), alpha)))
            wide = g.pivot(index=["seed", "case"], columns="regime", values=metric).dropna()
            if {"baseline", "causal"} <= set(wide.columns):
                rows.append(
                    _row(
                        "h5", head, "delta", metric, paired(wide["causal"], wide["baseline"], alpha)
                    )
                )
    return pd.DataFrame(rows, columns=SUMMARY_SCHEMA.names)


def estimate(summary: pd.DataFrame, table: str, head: str, row: str, metric: str) -> Estimate:
    hit = summary[
        (summary["table"] == table)
        & (summary["head"] == head)
        & (summary["row"] == row)
        & (summary["metric"] == metric)
    ]
    r = hit.iloc[0]
    return Estimate(r["mean"], r["low"], r["high"], int(r["n"]), r["p"])


def unsafe_share(flights: pd.DataFrame) -> float:
    """Share of flights ended by a hard safety limit."""
    return float(flights["termination"].isin(SAFETY_ENDS).mean())


def summarize(inputs: Inputs, alpha: float) -> pd.DataFrame:
    """Every table's summary rows (report/summary.parquet)."""
    return pd.concat(
        [
            table3(inputs.metrics, alpha),
            table4(inputs.metrics, alpha),
            closed_loop_table(inputs.loop, alpha),
            explained_table(inputs.flights, alpha),
            h5_table(inputs.cases, alpha),
            h6_table(inputs.metrics, inputs.truths, alpha),
        ],
        ignore_index=True,
    )
