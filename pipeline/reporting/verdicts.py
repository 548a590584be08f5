"""The verdicts on H1-H5, each computed from the summary rows with the report's thresholds."""

from __future__ import annotations

import pandas as pd

from pipeline.config import ReportConfig
from pipeline.reporting.stats import MIN_TEST_N, Estimate, stars
from pipeline.reporting.summary import estimate, unsafe_share

__all__ = ["h5_verdict", "h6_verdict", "p_label", "verdicts"]


def p_label(est: Estimate) -> str:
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


def verdicts(summary: pd.DataFrame, loop: pd.DataFrame, cfg: ReportConfig) -> list[str]:
    """One line per hypothesis H1-H4, each computed from the numbers with cfg's thresholds."""
    heads = list(dict.fromkeys(summary.loc[summary["table"] == "table3", "head"]))
    lines = []
    # H1: alignment higher under the causal regime, for every head (significantly, when tested).
    deltas = [estimate(summary, "table3", head, "delta", "alignment") for head in heads]
    up = [d.mean > 0 for d in deltas]
    ok = [d.mean > 0 and (not d.tested or d.p < cfg.alpha) for d in deltas]
    cells = [f"{head} {d.mean:+.3f} ({p_label(d)})" for head, d in zip(heads, deltas, strict=True)]
    untested = not any(d.tested for d in deltas)
    verdict = _overall(ok, up) + (
        " (direction only: no test was run)" if untested and all(ok) else ""
    )
    lines.append(
        f"**H1** causal alignment rises under CCW-Net for every head: **{verdict}**. "
        f"Δ alignment: {', '.join(cells)}."
    )
    # H2: closed-loop flying no worse than the frozen expert: the task (in-cone fraction, in
    # which losing the lead already counts as time outside) and safety (limits), separately.
    expert = loop[loop["head"] == "expert"]
    e_in = estimate(summary, "closed_loop", "expert", "expert", "in_cone").mean
    e_unsafe, e_soft = unsafe_share(expert), expert["safety_violations"].mean()
    ok, cells = [], []
    for head in heads:
        mine = loop[(loop["head"] == head) & (loop["regime"] == "causal")]
        inc = estimate(summary, "closed_loop", head, "causal", "in_cone").mean
        unsafe, soft = unsafe_share(mine), mine["safety_violations"].mean()
        ok.append(e_in - inc <= cfg.in_cone_tolerance and unsafe <= e_unsafe and soft <= e_soft)
        cells.append(
            f"{head} in-cone {inc:.3f} vs {e_in:.3f}, safety ends {unsafe:.0%} vs "
            f"{e_unsafe:.0%}, soft-limit steps {_soft(mine)} vs {_soft(expert)}, "
            f"lost-lead ends {_lost(mine):.0%} vs {_lost(expert):.0%}"
        )
    lines.append(
        f"**H2** the causal wrappers fly no worse than the frozen expert (in-cone drop "
        f"≤ {cfg.in_cone_tolerance}; no more safety ends or soft-limit steps per "
        f"flight): **{_overall(ok)}**. {'; '.join(cells)}."
    )
    # H3: test MSE no worse than the baseline wrapper's.
    ok, cells = [], []
    for head in heads:
        d = estimate(summary, "table3", head, "delta", "mse")
        ok.append(d.mean <= cfg.mse_tolerance)
        cells.append(f"{head} {d.mean:+.4f} ({p_label(d)})")
    lines.append(
        f"**H3** test MSE stays within {cfg.mse_tolerance} of the baseline wrapper: "
        f"**{_overall(ok)}**. Δ MSE: {', '.join(cells)}."
    )
    # H4: concept accuracies no worse than the baseline wrapper's.
    ok, cells = [], []
    for head in heads:
        d_ll = estimate(summary, "table3", head, "delta", "acc_Lead_Lag")
        d_cd = estimate(summary, "table3", head, "delta", "acc_Climb_Dive")
        ok.append(min(d_ll.mean, d_cd.mean) >= -cfg.accuracy_tolerance)
        cells.append(
            f"{head} LL {d_ll.mean:+.3f} ({p_label(d_ll)}), CD {d_cd.mean:+.3f} ({p_label(d_cd)})"
        )
    lines.append(
        f"**H4** concept accuracies drop by at most {cfg.accuracy_tolerance} against "
        f"the baseline: **{_overall(ok)}**. {'; '.join(cells)}."
    )
    extra = [h5_verdict(summary, cfg), h6_verdict(summary, cfg)]
    return lines + [line for line in extra if line]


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
        d = estimate(summary, "h5", head, "delta", "cos_da")
        o = estimate(summary, "h5", head, "delta", "outcome_agrees")
        up.append(d.mean > 0)
        ok.append(d.mean > 0 and d.tested and d.p < cfg.alpha)
        cells.append(
            f"{head} Δcos {d.mean:+.3f} ({p_label(d)}), Δoutcome {o.mean:+.3f} ({p_label(o)})"
        )
    return (
        f"**H5** (beyond the paper) the causal regime's explanations predict what an "
        f"intervention on a concept does in flight better than the baseline's (action: "
        f"cos(dy, -Δâ_j) at t0; outcome: the flown consequence has the concept's sign): "
        f"**{_overall(ok)}** at the action level. {'; '.join(cells)}."
    )


def h6_verdict(summary: pd.DataFrame, cfg: ReportConfig) -> str:
    """H6 (beyond the paper): the causal regime's explanations agree with the expert's own
    counterfactuals more than the baseline's (cos(Δâ_j, Δa_true), paired by seed)."""
    part = summary[(summary["table"] == "h6") & (summary["row"] == "delta")]
    heads = list(dict.fromkeys(part["head"]))
    if not heads:
        return ""
    ok, cells = [], []
    for head in heads:
        d = estimate(summary, "h6", head, "delta", "cf_agreement")
        ok.append(d.mean > 0 and d.tested and d.p < cfg.alpha)
        causal = estimate(summary, "h6", head, "causal", "cf_agreement")
        cells.append(f"{head} {causal.mean:.3f}, Δ {d.mean:+.3f} ({p_label(d)})")
    return (
        f"**H6** (beyond the paper) the causal regime's explanations agree with the frozen "
        f"expert's own concept counterfactuals more than the baseline's (mean cos(Δâ_j, "
        f"Δa_true), paired by seed): **{_overall(ok)}**. {'; '.join(cells)}."
    )


def _lost(flights: pd.DataFrame) -> float:
    return float((flights["termination"] == "lost_lead").mean())


def _soft(flights: pd.DataFrame) -> str:
    return f"{int(flights['safety_violations'].sum())} in {len(flights)} flights"
