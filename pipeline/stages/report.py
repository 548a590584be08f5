"""Stage `report`: tables, figures and H1-H4 verdicts from the parquet files alone (`make report`).

Inputs: eval/metrics.parquet, eval/closed_loop.parquet, eval/flights.parquet, ccwnet/runs.parquet
and each run's history.parquet, expert/eval.parquet, label_balance.parquet and timings/*.parquet.
Outputs in <data>/report/ (built beside it and put in place whole): the PNG figures,
summary.parquet (every number of the tables, with its interval and test), REPORT.md (the Make
target, with the provenance of every stage) and config.json (the stage's provenance record).
Nothing is retrained or re-estimated: rerunning the stage redraws everything in seconds.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from aircraft.trail_env import SAFETY_ENDS, TIME_LIMIT
from pipeline import figures
from pipeline.artifacts import read_table, require, staged_folder, write_table
from pipeline.cli import StageError, stage_main
from pipeline.concepts import JOINT_LABELS, SPEC, joint_name
from pipeline.config import Profile, ReportConfig, read_profile
from pipeline.explained import track_flight
from pipeline.flights import GENERATED
from pipeline.label_tables import BALANCE_SCHEMA
from pipeline.provenance import STAGES, stamp, status, write_record
from pipeline.run_tables import (
    CLOSED_LOOP_SCHEMA,
    FLIGHTS_SCHEMA,
    INTERVENTIONS_SCHEMA,
    METRICS_SCHEMA,
    RUNS_SCHEMA,
    SUMMARY_SCHEMA,
    history_schema,
)
from pipeline.stats import MIN_TEST_N, Estimate, mean_ci, paired, stars
from pipeline.tables import EVAL_SCHEMA, EXPERT_BASELINES, TIMING_SCHEMA

__all__ = ["Inputs", "closed_loop_table", "load_inputs", "main", "table3", "verdicts"]

TABLE3 = (("mse", "test MSE", 4), ("acc_Lead_Lag", "Acc-LL", 3), ("acc_Climb_Dive", "Acc-CD", 3),
          ("acc_all_Climb_Dive", "Acc-CD all rows", 3), ("alignment", "alignment", 3))  # fmt: skip
"""(metrics column, label, decimals) of Table 3's columns: Acc-CD on the rows where Climb/Dive is
labelled (outside the level-flight deadband), and on all rows against the sign of the angle."""
TABLE4 = (("coverage", 3), ("accepts_per_sample", 1), ("accepts_fraction", 3), ("ess", 1),
          ("fallback_rate", 4), ("dist_min", 4), ("dist_median", 3), ("dist_p90", 3))  # fmt: skip
"""(metrics column, decimals) of Table 4: accepts as a count and as a fraction of the target
group (the paper's), the fallback rate shown in percent as the paper does."""
TABLE4_HEADERS = {"accepts_per_sample": "accepts (count)", "accepts_fraction": "accepts (fraction)",
                  "fallback_rate": "fallback %"}  # fmt: skip
HEADLINE = ("<!-- headline -->", "<!-- /headline -->")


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


def load_inputs(data: Path) -> Inputs:
    """All inputs, each checked against its schema (a bad one names its file and column)."""
    runs = read_table(data / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    parts = []
    for run in runs.itertuples():
        history = read_table(data / run.path / "history.parquet", history_schema())
        parts.append(history.assign(head=run.head, regime=run.regime, seed=run.seed))
    timing_files = sorted((data / "timings").glob("*.parquet"))
    timings = [read_table(p, TIMING_SCHEMA) for p in timing_files]
    return Inputs(
        read_table(data / "eval" / "metrics.parquet", METRICS_SCHEMA),
        read_table(data / "eval" / "closed_loop.parquet", CLOSED_LOOP_SCHEMA),
        read_table(data / "eval" / "flights.parquet", FLIGHTS_SCHEMA),
        runs,
        pd.concat(parts, ignore_index=True),
        read_table(data / "expert" / "eval.parquet", EVAL_SCHEMA),
        read_table(data / "label_balance.parquet", BALANCE_SCHEMA),
        pd.concat(timings, ignore_index=True) if timings else TIMING_SCHEMA.empty(),
        read_profile(data / "eval" / "config.json", "evaluate"),
        read_table(data / "eval" / "interventions.parquet", INTERVENTIONS_SCHEMA),
    )


# ------------------------------------------------------------------ tables
def _row(table: str, head: str, row: str, metric: str, est: Estimate) -> dict:
    return {"table": table, "head": head, "row": row, "metric": metric, "mean": est.mean,
            "low": est.low, "high": est.high, "n": est.n, "p": est.p}  # fmt: skip


def table3(metrics: pd.DataFrame, alpha: float) -> pd.DataFrame:
    """Per head: baseline and causal means over seeds, and the paired causal - baseline delta."""
    rows = []
    for head in dict.fromkeys(metrics["head"]):
        part = metrics[metrics["head"] == head]
        both = part[part["regime"] == "baseline"].merge(
            part[part["regime"] == "causal"], on="seed", suffixes=("_b", "_c"))  # fmt: skip
        for metric, _, _ in TABLE3:
            for regime in ("baseline", "causal"):
                values = part.loc[part["regime"] == regime, metric]
                rows.append(_row("table3", head, regime, metric, mean_ci(values, alpha)))
            est = paired(both[f"{metric}_c"], both[f"{metric}_b"], alpha)
            rows.append(_row("table3", head, "delta", metric, est))
    return pd.DataFrame(rows)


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
        values = {"acc_Lead_Lag": acc_ll, "acc_Climb_Dive": acc_cd,
                  "alignment": np.nanmean(cos), "phi_mu": g["phi_mu"].mean()}  # fmt: skip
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


H5_METRICS = (("cos_da", "cos(dy, -Δâ)", 3), ("sign_da", "sign agreement, Δâ", 3),
              ("cos_ie", "cos(dy, -IE)", 3), ("outcome_agrees", "outcome agrees", 3))  # fmt: skip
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
                rows.append(_row("h5", head, "delta", metric,
                                 paired(wide["causal"], wide["baseline"], alpha)))  # fmt: skip
    return pd.DataFrame(rows, columns=SUMMARY_SCHEMA.names)


# ---------------------------------------------------------------- verdicts
def _get(summary: pd.DataFrame, table: str, head: str, row: str, metric: str) -> Estimate:
    hit = summary[(summary["table"] == table) & (summary["head"] == head) & (summary["row"] == row)
                  & (summary["metric"] == metric)]  # fmt: skip
    r = hit.iloc[0]
    return Estimate(r["mean"], r["low"], r["high"], int(r["n"]), r["p"])


def _p(est: Estimate) -> str:
    if est.tested:
        return f"p={est.p:.3g}{stars(est.p)}"
    return (
        f"no test, n={est.n} < {MIN_TEST_N}"
        if est.n < MIN_TEST_N
        else "no test: all differences equal"
    )


def _overall(results: list[bool], partial: list[bool] | None = None) -> str:
    if all(results):
        return "supported"
    if any(results) or (partial and any(partial)):
        return "partly supported"
    return "not supported"


def _lost(flights: pd.DataFrame) -> float:
    return float((flights["termination"] == "lost_lead").mean())


def _soft(flights: pd.DataFrame) -> str:
    return f"{int(flights['safety_violations'].sum())} in {len(flights)} flights"


def _unsafe(flights: pd.DataFrame) -> float:
    """Share of flights ended by a hard safety limit."""
    return float(flights["termination"].isin(SAFETY_ENDS).mean())


def verdicts(summary: pd.DataFrame, loop: pd.DataFrame, cfg: ReportConfig) -> list[str]:
    """One line per hypothesis H1-H4, each computed from the numbers with cfg's thresholds."""
    heads = list(dict.fromkeys(summary.loc[summary["table"] == "table3", "head"]))
    lines = []
    # H1: alignment higher under the causal regime, for every head (significantly, when tested).
    deltas = [_get(summary, "table3", head, "delta", "alignment") for head in heads]
    up = [d.mean > 0 for d in deltas]
    ok = [d.mean > 0 and (not d.tested or d.p < cfg.alpha) for d in deltas]
    cells = [f"{head} {d.mean:+.3f} ({_p(d)})" for head, d in zip(heads, deltas, strict=True)]
    untested = not any(d.tested for d in deltas)
    verdict = _overall(ok, up) + (
        " (direction only: no test was run)" if untested and all(ok) else ""
    )
    lines.append(f"**H1** causal alignment rises under CCW-Net for every head: **{verdict}**. "
                 f"Δ alignment: {', '.join(cells)}.")  # fmt: skip
    # H2: closed-loop flying no worse than the frozen expert: the task (in-cone fraction, in
    # which losing the lead already counts as time outside) and safety (limits), separately.
    expert = loop[loop["head"] == "expert"]
    e_in = _get(summary, "closed_loop", "expert", "expert", "in_cone").mean
    e_unsafe, e_soft = _unsafe(expert), expert["safety_violations"].mean()
    ok, cells = [], []
    for head in heads:
        mine = loop[(loop["head"] == head) & (loop["regime"] == "causal")]
        inc = _get(summary, "closed_loop", head, "causal", "in_cone").mean
        unsafe, soft = _unsafe(mine), mine["safety_violations"].mean()
        ok.append(e_in - inc <= cfg.in_cone_tolerance and unsafe <= e_unsafe and soft <= e_soft)
        cells.append(f"{head} in-cone {inc:.3f} vs {e_in:.3f}, safety ends {unsafe:.0%} vs "
                     f"{e_unsafe:.0%}, soft-limit steps {_soft(mine)} vs {_soft(expert)}, "
                     f"lost-lead ends {_lost(mine):.0%} vs {_lost(expert):.0%}")  # fmt: skip
    lines.append(f"**H2** the causal wrappers fly no worse than the frozen expert (in-cone drop "
                 f"≤ {cfg.in_cone_tolerance}; no more safety ends or soft-limit steps per "
                 f"flight): **{_overall(ok)}**. {'; '.join(cells)}.")  # fmt: skip
    # H3: test MSE no worse than the baseline wrapper's.
    ok, cells = [], []
    for head in heads:
        d = _get(summary, "table3", head, "delta", "mse")
        ok.append(d.mean <= cfg.mse_tolerance)
        cells.append(f"{head} {d.mean:+.4f} ({_p(d)})")
    lines.append(f"**H3** test MSE stays within {cfg.mse_tolerance} of the baseline wrapper: "
                 f"**{_overall(ok)}**. Δ MSE: {', '.join(cells)}.")  # fmt: skip
    # H4: concept accuracies no worse than the baseline wrapper's.
    ok, cells = [], []
    for head in heads:
        d_ll = _get(summary, "table3", head, "delta", "acc_Lead_Lag")
        d_cd = _get(summary, "table3", head, "delta", "acc_Climb_Dive")
        ok.append(min(d_ll.mean, d_cd.mean) >= -cfg.accuracy_tolerance)
        cells.append(f"{head} LL {d_ll.mean:+.3f} ({_p(d_ll)}), CD {d_cd.mean:+.3f} ({_p(d_cd)})")
    lines.append(f"**H4** concept accuracies drop by at most {cfg.accuracy_tolerance} against "
                 f"the baseline: **{_overall(ok)}**. {'; '.join(cells)}.")  # fmt: skip
    h5 = h5_verdict(summary, cfg)
    return lines + ([h5] if h5 else [])


def h5_verdict(summary: pd.DataFrame, cfg: ReportConfig) -> str:
    """H5 (beyond the paper): the causal regime's explanations predict in-flight interventions
    better than the baseline's, at the action level (cos(dy, -Da), paired by case); the
    outcome level is reported beside it."""
    part = summary[(summary["table"] == "h5") & (summary["row"] == "delta")]
    heads = list(dict.fromkeys(part["head"]))
    if not heads:
        return ""
    ok, up, cells = [], [], []
    for head in heads:
        d = _get(summary, "h5", head, "delta", "cos_da")
        o = _get(summary, "h5", head, "delta", "outcome_agrees")
        up.append(d.mean > 0)
        ok.append(d.mean > 0 and d.tested and d.p < cfg.alpha)
        cells.append(f"{head} Δcos {d.mean:+.3f} ({_p(d)}), Δoutcome {o.mean:+.3f} ({_p(o)})")
    return (f"**H5** (beyond the paper) the causal regime's explanations predict what an "
            f"intervention on a concept does in flight better than the baseline's (action: "
            f"cos(dy, -Δâ_j) at t0; outcome: the flown consequence has the concept's sign): "
            f"**{_overall(ok)}** at the action level. {'; '.join(cells)}.")  # fmt: skip


# ---------------------------------------------------------------- markdown
def _cell(est: Estimate, digits: int, signed: bool = False) -> str:
    sign = "+" if signed else ""
    text = f"{est.mean:{sign}.{digits}f}"
    if not math.isnan(est.low):
        text += f" ± {est.half_width:.{digits}f}"
    return text


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def _md_table3(summary: pd.DataFrame) -> str:
    rows = []
    for head in dict.fromkeys(summary.loc[summary["table"] == "table3", "head"]):
        for row in ("baseline", "causal", "delta"):
            cells = []
            for metric, _, digits in TABLE3:
                est = _get(summary, "table3", head, row, metric)
                cell = _cell(est, digits, signed=row == "delta")
                cells.append(cell + (f" ({_p(est)})" if row == "delta" else ""))
            rows.append([head, "Δ" if row == "delta" else row, *cells])
    return _table(["head", "regime", *(label for _, label, _ in TABLE3)], rows)


def _md_table4(summary: pd.DataFrame) -> str:
    part = summary[summary["table"] == "table4"]
    rows = []
    for (head, regime), _ in part.groupby(["head", "row"], sort=False):
        rows.append([head, regime, *(_table4_cell(_get(summary, "table4", head, regime, m).mean, m, d)
                                     for m, d in TABLE4)])  # fmt: skip
    return _table(["head", "regime", *(TABLE4_HEADERS.get(m, m) for m, _ in TABLE4)], rows)


def _table4_cell(value: float, metric: str, digits: int) -> str:
    if metric == "fallback_rate":
        return f"{100.0 * value:.{max(digits - 2, 0)}f}"
    return f"{value:.{digits}f}"


def _same_matches(metrics: pd.DataFrame) -> str:
    diag = metrics[[m for m, _ in TABLE4]].round(12)
    if len(diag.drop_duplicates()) == 1:
        return (
            "Matching reads only covariates and treatments, not the model, so every run "
            "has the same matches and the same diagnostics."
        )
    return ""


def _md_closed_loop(summary: pd.DataFrame, loop: pd.DataFrame) -> str:
    rows = []
    for (head, regime), g in loop.groupby(["head", "regime"], sort=False):
        est = _get(summary, "closed_loop", head, regime, "in_cone")
        delta = "—"
        if head != "expert":
            d = _get(summary, "closed_loop", head, f"delta_expert_{regime}", "in_cone")
            delta = f"{_cell(d, 3, signed=True)} ({_p(d)})"
        rows.append([head, regime, str(len(g)), _cell(est, 3), delta,
                     f"{g['time_outside_s'].mean():.1f}", f"{g['worst_range_ft'].max():.0f}",
                     f"{g['worst_aspect_deg'].max():.1f}", str(int(g["safety_violations"].sum())),
                     str(int((g["termination"] == "lost_lead").sum())),
                     str(round(_unsafe(g) * len(g)))])  # fmt: skip
    header = ["policy", "regime", "flights", "in-cone", "Δ vs expert", "time outside, s (mean)",
              "worst range excursion, ft", "worst aspect excursion, deg",
              "soft-limit steps (total)", "lost-lead ends", "safety ends"]  # fmt: skip
    return _table(header, rows)


def _md_explained(summary: pd.DataFrame) -> str:
    part = summary[summary["table"] == "explained"]
    rows = []
    for (head, regime), g in part.groupby(["head", "row"], sort=False):
        v = g.set_index("metric")
        rows.append([head, regime, str(int(v.loc["alignment", "n"])),
                     *(f"{v.loc[m, 'mean']:.3f}" for m in ("acc_Lead_Lag", "acc_Climb_Dive",
                                                          "alignment", "phi_mu"))])  # fmt: skip
    return _table(["head", "regime", "steps", "Acc-LL", "Acc-CD", "alignment", "φ_μ"], rows)


def _md_h5(summary: pd.DataFrame, inputs: Inputs) -> list[str]:
    cases = inputs.cases
    if cases.empty:
        return []
    ev = inputs.evaluated.evaluate
    rows = []
    for head in dict.fromkeys(cases["head"]):
        for row in ("baseline", "causal", "delta"):
            cells = []
            for metric, _, digits in H5_METRICS:
                est = _get(summary, "h5", head, row, metric)
                cells.append(_cell(est, digits, signed=row == "delta")
                             + (f" ({_p(est)})" if row == "delta" else ""))  # fmt: skip
            n = _get(summary, "h5", head, row, "cos_da").n
            rows.append([head, "Δ" if row == "delta" else row, str(n), *cells])
    table = _table(["head", "regime", "cases", *(label for _, label, _ in H5_METRICS)], rows)
    ended = int(cases["outcome_agrees"].isna().sum())
    return [
        "## H5: explanations tested in flight (beyond the paper)",
        "",
        f"{ev.interventions} cases (held-out flight, t0, concept pair), the same for every "
        f"explained run: the flight is replayed to t0, then flown for "
        f"{ev.intervention_window_s:g} s with the pair's concept vectors swapped for matched "
        f"donors' of its other concept (the swap behind IE_j). dy is the change of the action "
        f"at t0. The explanation predicts -Δâ_j for leaving the active concept j, the data "
        f"-IE_j. The outcome agrees when the flown consequence at the window's end has the "
        f"concept's sign against the factual flight: to Lead closes range, to Lag opens it, to "
        f"Climb ends higher, to Dive lower. Mean ± {1 - inputs.evaluated.report.alpha:.0%} "
        f"interval over cases; Δ = causal - baseline paired by case. "
        f"{ended} what-ifs ended before their window did (no outcome). cos(dy, -IE) compares two "
        f"independent Monte Carlo draws of the same swap (the flown one and the explanation's, "
        f"S donors each): it is the estimate's own noise, not a test of the explanation.",
        "",
        table,
        "",
        "![h5](h5.png)",
        "",
    ]


def _md_context(inputs: Inputs) -> str:
    lines = ["Planner, teacher and expert on the held-out flights (expert/eval.parquet): "
             "generated lead plans on the held-out seeds, and the hand-written plans "
             "(aircraft.hand_plans) outside the generator's ranges.", "",
             _md_expert_eval(inputs.expert_eval), "",
             "Joint concept labels per split (label_balance.parquet):", ""]  # fmt: skip
    bal = inputs.balance
    rows = []
    for split, g in bal.groupby("split", sort=False):
        shares = {(r.concept_lead, r.concept_climb): r.share for r in g.itertuples()}
        rows.append([split, str(int(g["rows"].sum())), *(f"{shares[j]:.3f}" for j in JOINT_LABELS)])
    lines.append(_table(["split", "rows", *(joint_name(*j) for j in JOINT_LABELS)], rows))
    return "\n".join(lines)


def _md_expert_eval(ev: pd.DataFrame) -> str:
    """In-cone means with 95% intervals per policy and kind of plan, and the expert's paired
    difference to the teacher."""
    rows = []
    kinds = np.where(ev["plan"] == GENERATED, "held-out seeds", "hand-written plans")
    for kind in dict.fromkeys(kinds):
        for policy, g in ev[kinds == kind].groupby("policy", sort=False):
            est = mean_ci(g["in_cone"])
            early = int((g["termination"] != TIME_LIMIT).sum())
            rows.append([kind, policy, str(len(g)), _cell(est, 3), f"{g['in_cone'].min():.3f}",
                         str(early)])  # fmt: skip
        part = ev[kinds == kind].pivot(index=["plan", "seed"], columns="policy", values="in_cone")
        for base in (b for b in EXPERT_BASELINES if {"expert", b} <= set(part.columns)):
            d = paired(part["expert"], part[base])
            test = f" (paired p = {d.p:.2g})" if d.tested else ""
            rows.append(
                [kind, f"expert - {base}", str(d.n), _cell(d, 3, signed=True) + test, "", ""]
            )
    return _table(["flights", "policy", "n", "in-cone mean ± 95% CI", "min", "early ends"], rows)


def _md_timings(timings: pd.DataFrame) -> str:
    if timings.empty:
        return "No stage timings recorded (timings/*.parquet are written by each stage's run)."
    order = [s for s in STAGES if s != "report"]  # the report times itself
    t = timings.set_index("stage").reindex([s for s in order if s in set(timings["stage"])])
    rows = [[s, f"{r['seconds'] / 60:.1f}", r["finished_utc"]] for s, r in t.iterrows()]
    rows.append(["total", f"{t['seconds'].sum() / 60:.1f}", ""])
    return _table(["stage", "minutes", "finished (UTC)"], rows)


# ----------------------------------------------------------------- figures
_FIGURES = {
    "alignment.png": "Causal alignment per concept, before (baseline) and after (causal) the causal loss",
    "deltas.png": "Change in MSE, alignment and concept accuracy due to the causal loss",
    "training.png": "Training curves of alignment, MSE and both accuracies, warm-up marked",
    "phi_mu.png": "Interaction share φ_μ per head and regime",
    "track.png": "3-D track of both aircraft, the chase coloured by its active concepts",
    "timeline.png": "The same flight over time: geometry and cone, concept scores, alignment",
    "h5.png": "H5: explanations against interventions flown in closed loop, per head and regime",
}


def _track_flight(inputs: Inputs, cfg: ReportConfig) -> int:
    try:
        return track_flight(inputs.flights, cfg.track_flight)
    except ValueError as err:
        raise StageError(f"track_flight: {err}") from None


def _warmup_epochs(histories: pd.DataFrame) -> int:
    """The first epoch with alignment, as the runs logged it."""
    aligning = histories.loc[histories["aligning"], "epoch"]
    return int(aligning.min()) if len(aligning) else int(histories["epoch"].max()) + 1


def draw(inputs: Inputs, summary: pd.DataFrame, cfg: ReportConfig, out: Path) -> int:
    """Every figure into out/; returns the flight seed of the track figure."""
    alpha = cfg.alpha
    figures.save(figures.alignment(inputs.metrics, list(SPEC.names), alpha), out / "alignment.png")
    deltas = summary[(summary["table"] == "table3") & (summary["row"] == "delta")]
    figures.save(figures.deltas(deltas, [(m, label) for m, label, _ in TABLE3]), out / "deltas.png")
    panels = [("val_alignment", "alignment"), ("val_mse", "MSE"),
              ("val_acc_Lead_Lag", "Acc-LL"), ("val_acc_Climb_Dive", "Acc-CD")]  # fmt: skip
    fig = figures.training(inputs.histories, panels, _warmup_epochs(inputs.histories))
    figures.save(fig, out / "training.png")
    figures.save(figures.phi_mu(inputs.metrics, alpha), out / "phi_mu.png")
    if not inputs.cases.empty:
        figures.save(figures.h5(inputs.cases, alpha), out / "h5.png")
    seed = _track_flight(inputs, cfg)
    shown = inputs.flights[
        (inputs.flights["regime"] == "causal") & (inputs.flights["flight_seed"] == seed)
    ]
    run_seed = int(shown["seed"].min())
    panels_by_head = {f"{h} causal s{run_seed}": g for h, g in
                      shown[shown["seed"] == run_seed].groupby("head", sort=False)}  # fmt: skip
    figures.save(figures.track(panels_by_head, f"Held-out flight {seed}"), out / "track.png")
    fig = figures.timeline(panels_by_head, inputs.evaluated.env.cone, list(SPEC.names))
    figures.save(fig, out / "timeline.png")
    return seed


# ------------------------------------------------------------------- stage
def build(profile: Profile, data: Path) -> Path:
    """Write the report of the data folder; returns the path of REPORT.md."""
    inputs = load_inputs(data)
    if inputs.flights.empty:
        raise StageError(
            f"{data / 'eval' / 'flights.parquet'}: no explained flights "
            f"(evaluate.explain_seeds names no trained seed; remake it: make evaluate)"
        )
    alpha = profile.report.alpha
    summary = pd.concat([table3(inputs.metrics, alpha), table4(inputs.metrics, alpha),
                         closed_loop_table(inputs.loop, alpha),
                         explained_table(inputs.flights, alpha),
                         h5_table(inputs.cases, alpha)], ignore_index=True)  # fmt: skip
    with staged_folder(data / "report") as out:
        seed = draw(inputs, summary, profile.report, out)
        write_table(summary, out / "summary.parquet", SUMMARY_SCHEMA)
        text = render(inputs, summary, profile, seed, data)
        (out / "REPORT.md").write_text(text)
        write_record(profile, profile, data, "report", staged=out)
    return data / "report" / "REPORT.md"


def provenance_lines(profile: Profile, data: Path) -> list[str]:
    """Per stage: the stamp its outputs were made with and whether it is still current (the
    report's own: the one it is being made with)."""
    lines = [status(profile, data, stage) for stage in STAGES if stage != "report"]
    made = stamp(profile, "report")
    lines.append(f"report: made under profile '{profile.name}', stamp {made['id']} (settings "
                 f"{made['settings_id']}, code {made['code_id']})")  # fmt: skip
    return lines


def render(
    inputs: Inputs, summary: pd.DataFrame, profile: Profile, track_seed: int, data: Path
) -> str:
    """REPORT.md's text."""
    cfg = profile.report
    n_seeds = inputs.metrics.groupby(["head", "regime"]).size().min()
    flown = inputs.evaluated
    ci = f"{1 - cfg.alpha:.0%}"
    parts = [
        f"# CCW-Net on the extended-trail F-16 expert: profile `{flown.name}`",
        "",
        f"Generated by `make report` from the parquet files in `{data}` alone. "
        f"Means over {n_seeds} seed(s) per head and regime, ± the half-width of the {ci} t "
        f"interval; Δ = causal - baseline paired by seed, two-sided paired t-test "
        f"(* p < 0.05, ** p < 0.01, *** p < 0.001; none with fewer than {MIN_TEST_N} seeds).",
        "",
        HEADLINE[0],
        "## Table 3: test split",
        "",
        _md_table3(summary),
        "",
        "## Hypotheses",
        "",
        *(f"- {line}" for line in verdicts(summary, inputs.loop, cfg)),
        HEADLINE[1],
        "",
        "![alignment](alignment.png)",
        "",
        "![deltas](deltas.png)",
        "",
        "## Table 4: overlap diagnostics of the test estimates",
        "",
        "Means over seeds; matches of the test rows against every training row "
        "(coverage = share of queries with a donor inside the caliper; accepts = eligible "
        "donors per query, as a count and as a fraction of the target group, the paper's "
        "measure; fallback = share of queries matched to their nearest neighbour, in percent). "
        + _same_matches(inputs.metrics),
        "",
        _md_table4(summary),
        "",
        "![phi_mu](phi_mu.png)",
        "",
        f"## Closed loop: held-out {flown.env.episode_s:g}-second flights",
        "",
        f"Every wrapped policy and the frozen expert fly the same {inputs.loop['flight_seed'].nunique()} "
        f"held-out flights. In-cone: mean over flights (run seeds averaged per flight) ± {ci} "
        f"interval over flights; Δ vs expert paired by flight. An early end counts as time outside.",
        "",
        _md_closed_loop(summary, inputs.loop),
        "",
        "Explanations on the flown steps (eval/flights.parquet: the wrapper's concepts against "
        "the geometric labels, and mean active cos(Δâ_j, IE_j) off the training distribution):",
        "",
        _md_explained(summary),
        "",
        f"![track](track.png)  \nFlight {track_seed}: the chase's track is coloured by the "
        f"concepts the causal wrapper holds active at each step; red crosses mark cone violations.",
        "",
        "![timeline](timeline.png)",
        "",
        "![training](training.png)",
        "",
        *_md_h5(summary, inputs),
        "## Context",
        "",
        _md_context(inputs),
        "",
        "## Stage wall-clock",
        "",
        _md_timings(inputs.timings),
        "",
        "## Provenance",
        "",
        "The stamp each stage's outputs were made with: its settings (its part of the profile and "
        "everything upstream), the code it runs and the library versions (see "
        "`data/<profile>/provenance/`). `make` reruns a stage whose stamp changed.",
        "",
        *(f"- {line}" for line in provenance_lines(profile, data)),
        "",
        "## Figures",
        "",
        *(f"- `{name}`: {what}" for name, what in _FIGURES.items()),
        "",
    ]
    return "\n".join(parts)


def headline(report: Path) -> str:
    """The headline section of a written REPORT.md."""
    text = report.read_text()
    start, end = (text.index(m) for m in HEADLINE)
    return text[start + len(HEADLINE[0]) : end].strip()


def show(profile: Profile, data: Path) -> None:
    path = require(data / "report" / "REPORT.md", "report")
    print(f"Report: {path}\n")
    print(headline(path))
    print("\nProvenance:")
    for stage in STAGES:
        print(f"  {status(profile, data, stage)}")


def main(argv: list[str] | None = None) -> None:
    stage_main("report", __doc__.splitlines()[0],
               lambda profile, data: print(f"report: {build(profile, data)}"), show, argv)  # fmt: skip


if __name__ == "__main__":
    main()
