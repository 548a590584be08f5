"""REPORT.md's text: the summary as markdown tables, the verdicts, the context and the provenance."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from aircraft.hand_plans import GENERATED
from aircraft.trail_env import TIME_LIMIT
from pipeline.concepts import JOINT_LABELS, SPEC, joint_name
from pipeline.config import Profile
from pipeline.flying.expert_effects import ESTIMATORS
from pipeline.infra.graph import STAGES
from pipeline.infra.provenance import stamp, status
from pipeline.reporting.stats import MIN_TEST_N, Estimate, mean_ci, paired
from pipeline.reporting.summary import (
    H5_METRICS,
    H6_METRICS,
    TABLE3,
    TABLE4,
    Inputs,
    estimate,
    unsafe_share,
)
from pipeline.reporting.verdicts import p_label, verdicts
from pipeline.tables.expert import EXPERT_BASELINES
from pipeline.tables.layout import FIGURES

__all__ = ["HEADLINE", "headline", "provenance_lines", "render"]


TABLE4_HEADERS = {
    "accepts_per_sample": "accepts (count)",
    "accepts_fraction": "accepts (fraction)",
    "fallback_rate": "fallback %",
}


HEADLINE = ("<!-- headline -->", "<!-- /headline -->")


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
                est = estimate(summary, "table3", head, row, metric)
                cell = _cell(est, digits, signed=row == "delta")
                cells.append(cell + (f" ({p_label(est)})" if row == "delta" else ""))
            rows.append([head, "Δ" if row == "delta" else row, *cells])
    return _table(["head", "regime", *(label for _, label, _ in TABLE3)], rows)


def _md_table4(summary: pd.DataFrame) -> str:
    part = summary[summary["table"] == "table4"]
    rows = []
    for (head, regime), _ in part.groupby(["head", "row"], sort=False):
        rows.append(
            [
                head,
                regime,
                *(
                    _table4_cell(estimate(summary, "table4", head, regime, m).mean, m, d)
                    for m, d in TABLE4
                ),
            ]
        )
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
        est = estimate(summary, "closed_loop", head, regime, "in_cone")
        delta = "—"
        if head != "expert":
            d = estimate(summary, "closed_loop", head, f"delta_expert_{regime}", "in_cone")
            delta = f"{_cell(d, 3, signed=True)} ({p_label(d)})"
        rows.append(
            [
                head,
                regime,
                str(len(g)),
                _cell(est, 3),
                delta,
                f"{g['time_outside_s'].mean():.1f}",
                f"{g['worst_range_ft'].max():.0f}",
                f"{g['worst_aspect_deg'].max():.1f}",
                str(int(g["safety_violations"].sum())),
                str(int((g["termination"] == "lost_lead").sum())),
                str(round(unsafe_share(g) * len(g))),
            ]
        )
    header = [
        "policy",
        "regime",
        "flights",
        "in-cone",
        "Δ vs expert",
        "time outside, s (mean)",
        "worst range excursion, ft",
        "worst aspect excursion, deg",
        "soft-limit steps (total)",
        "lost-lead ends",
        "safety ends",
    ]
    return _table(header, rows)


def _md_explained(summary: pd.DataFrame) -> str:
    part = summary[summary["table"] == "explained"]
    rows = []
    for (head, regime), g in part.groupby(["head", "row"], sort=False):
        v = g.set_index("metric")
        rows.append(
            [
                head,
                regime,
                str(int(v.loc["alignment", "n"])),
                *(
                    f"{v.loc[m, 'mean']:.3f}"
                    for m in ("acc_Lead_Lag", "acc_Climb_Dive", "alignment", "phi_mu")
                ),
            ]
        )
    return _table(["head", "regime", "steps", "Acc-LL", "Acc-CD", "alignment", "φ_μ"], rows)


def _regime_cells(
    summary: pd.DataFrame, table: str, head: str, row: str, metrics: tuple
) -> list[str]:
    """One row's cells of a (metric, label, digits) table: the delta row signed, with its p."""
    cells = []
    for metric, _, digits in metrics:
        est = estimate(summary, table, head, row, metric)
        delta = row == "delta"
        cells.append(_cell(est, digits, signed=delta) + (f" ({p_label(est)})" if delta else ""))
    return cells


def _md_h5(summary: pd.DataFrame, inputs: Inputs) -> list[str]:
    cases = inputs.cases
    if cases.empty:
        return []
    ev = inputs.evaluated.evaluate
    rows = []
    for head in dict.fromkeys(cases["head"]):
        for row in ("baseline", "causal", "delta"):
            n = estimate(summary, "h5", head, row, "cos_da").n
            rows.append(
                [
                    head,
                    "Δ" if row == "delta" else row,
                    str(n),
                    *_regime_cells(summary, "h5", head, row, H5_METRICS),
                ]
            )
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


_ESTIMATOR_LABELS = {
    "ie": "matching (IE)",
    "naive": "naive contrast",
    "reg": "regression adjustment",
}


def _md_h6_estimators(summary: pd.DataFrame, concepts: list[str]) -> tuple[str, str]:
    """The estimates against the truth per concept, and a sentence on matching vs naive."""
    rows, better = [], []
    for estimator in ESTIMATORS:
        cells = []
        for c in concepts:
            cos = estimate(summary, "h6_estimators", "expert", estimator, f"cos_{c}")
            sign = estimate(summary, "h6_estimators", "expert", estimator, f"sign_{c}")
            cells.append(f"{_cell(cos, 3)} / {sign.mean:.2f}")
        rows.append([_ESTIMATOR_LABELS[estimator], *cells])
    for c in concepts:
        ie = estimate(summary, "h6_estimators", "expert", "ie", f"cos_{c}")
        naive = estimate(summary, "h6_estimators", "expert", "naive", f"cos_{c}")
        better.append(ie.mean > naive.mean)
    n = [str(estimate(summary, "h6_estimators", "expert", "ie", f"cos_{c}").n) for c in concepts]
    table = _table(
        ["estimate", *(f"{c} (n = {k})" for c, k in zip(concepts, n, strict=True))], rows
    )
    won = [c for c, b in zip(concepts, better, strict=True) if b]
    lost = [c for c, b in zip(concepts, better, strict=True) if not b]
    if not lost:
        verdict = "Matching beats the naive contrast on every concept."
    else:
        verdict = f"Matching does **not** beat the naive contrast on {', '.join(lost)}" + (
            f" (it does on {', '.join(won)})." if won else "."
        )
    return table, verdict


def _md_h6_leaning(leaning: pd.DataFrame) -> str:
    """Per concept: the matching estimate's agreement with all covariates, the three whose
    removal moves it most, and what adding the unused one does."""
    rows = []
    for concept, g in leaning.groupby("concept", sort=False):
        base = g.loc[g["variant"] == "all", "cos_mean"].iloc[0]
        out = g[g["variant"].str.startswith("without_")]
        top = out.loc[out["shift"].abs().sort_values(ascending=False).index[:3]]
        added = g[g["variant"].str.startswith("with_")].iloc[0]
        rows.append(
            [
                concept,
                f"{base:.3f}",
                "; ".join(f"{r.covariate} {r.shift:+.3f}" for r in top.itertuples()),
                f"{added['covariate']} {added['shift']:+.3f}",
            ]
        )
    header = ["concept", "cos, all covariates", "largest moves, one left out", "one added"]
    return _table(header, rows)


def _md_h6(summary: pd.DataFrame, inputs: Inputs) -> list[str]:
    truths = inputs.truths
    made = truths[truths["skipped"] == ""]
    if made.empty or not (summary["table"] == "h6_estimators").any():
        return []
    ev = inputs.evaluated.evaluate
    metrics = set(summary.loc[summary["table"] == "h6_estimators", "metric"])
    concepts = [c for c in SPEC.names if f"cos_{c}" in metrics]
    estimators, verdict = _md_h6_estimators(summary, concepts)
    skipped = truths.loc[truths["skipped"] != "", "skipped"].value_counts()
    reasons = ", ".join(f"{k} {v}" for k, v in skipped.items()) or "none"
    rows = []
    for head in dict.fromkeys(summary.loc[summary["table"] == "h6", "head"]):
        for row in ("baseline", "causal", "delta"):
            cells = _regime_cells(summary, "h6", head, row, H6_METRICS)
            rows.append([head, "Δ" if row == "delta" else row, *cells])
    runs = _table(["head", "regime", *(label for _, label, _ in H6_METRICS)], rows)
    alpha = inputs.evaluated.report.alpha
    return [
        "## H6: explanations against the expert's own counterfactuals (beyond the paper)",
        "",
        f"{len(truths) // 2} test steps, each pair flipped by the smallest rotation of the chase's "
        f"velocity and attitude that changes its label by the labelling rule, "
        f'{ev.counterfactual_margin_deg:g}° past the boundary (docs/definitions.md, "Concept '
        f'counterfactuals"); {len(made)} counterfactuals made, skipped: {reasons}; '
        f"{made['other_moved'].mean():.0%} of them move the other pair's label too. The frozen "
        f"expert's answer, Δa_true = a(x) - a(x_cf), is the truth every estimate is held to.",
        "",
        f"The estimates of Δa_true from the logged rows alone, per concept the step had: mean "
        f"cos ± {1 - alpha:.0%} interval / share of action channels whose sign agrees. {verdict}",
        "",
        estimators,
        "",
        "What matching leans on that it could miss: its agreement with the truth (mean cos) "
        "with every covariate the stage matches on, and how far it moves with each left out "
        "in turn (the three largest moves), or with a covariate it does not use added (the "
        'lead\'s pitch attitude): the empirical answer to "what if a confounder were missing".',
        "",
        _md_h6_leaning(inputs.leaning),
        "",
        f"Each run's explanations against the truth, means over seeds ± {1 - alpha:.0%} "
        f"interval, Δ = causal - baseline paired by seed: cos(Δâ_j, Δa_true) for the concept the "
        f"pair had; cos(IE_j, Δa_true), the run's own alignment target; and the response cos, "
        f"the wrapper's own action change on x_cf against the expert's (its fidelity off the "
        f"logged distribution).",
        "",
        runs,
        "",
        "![h6](h6.png)",
        "",
    ]


def _md_context(inputs: Inputs) -> str:
    lines = [
        "Planner, teacher and expert on the held-out flights (expert/eval.parquet): "
        "generated lead plans on the held-out seeds, and the hand-written plans "
        "(aircraft.hand_plans) outside the generator's ranges.",
        "",
        _md_expert_eval(inputs.expert_eval),
        "",
        "Joint concept labels per split (label_balance.parquet):",
        "",
    ]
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
            rows.append(
                [kind, policy, str(len(g)), _cell(est, 3), f"{g['in_cone'].min():.3f}", str(early)]
            )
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
    rows = [
        [s, f"{r['seconds'] / 60:.1f}", f"{r['peak_gib']:.2f}", r["finished_utc"]]
        for s, r in t.iterrows()
    ]
    rows.append(
        ["total", f"{t['seconds'].sum() / 60:.1f}", f"{t['peak_gib'].max():.2f} (largest)", ""]
    )
    return _table(["stage", "minutes", "peak memory (GiB)", "finished (UTC)"], rows)


def provenance_lines(profile: Profile, data: Path) -> list[str]:
    """Per stage: the stamp its outputs were made with and whether it is still current (the
    report's own: the one it is being made with)."""
    lines = [status(profile, data, stage) for stage in STAGES if stage != "report"]
    made = stamp(profile, "report")
    lines.append(
        f"report: made under profile '{profile.name}', stamp {made['id']} (settings "
        f"{made['settings_id']}, code {made['code_id']})"
    )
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
        *_md_overrides(flown),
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
        *_md_h6(summary, inputs),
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
        *(f"- `{name}`: {what}" for name, what in FIGURES.items()),
        "",
    ]
    return "\n".join(parts)


def _md_overrides(flown: Profile) -> list[str]:
    """Which settings the run changed from its named profile (Make's SET=), if any."""
    if not flown.overrides:
        return []
    items = ", ".join(f"`{o}`" for o in flown.overrides)
    return [
        f"Settings changed from profile `{flown.base}` for this run (`SET=`): {items}; "
        f"the rest is the `{flown.base}` profile's.",
        "",
    ]


def headline(report: Path) -> str:
    """The headline section of a written REPORT.md."""
    text = report.read_text()
    start, end = (text.index(m) for m in HEADLINE)
    return text[start + len(HEADLINE[0]) : end].strip()
