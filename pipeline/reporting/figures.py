"""The report's figures, each drawn from tables alone and saved atomically as PNG."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display, the same output everywhere

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from pipeline.concepts import JOINT_LABELS, joint_name
from pipeline.infra.artifacts import atomic_path
from pipeline.reporting.stats import mean_ci

__all__ = ["alignment", "deltas", "phi_mu", "save", "timeline", "track", "training"]

REGIME_COLOURS = {"baseline": "tab:red", "causal": "tab:blue"}  # as in the paper's figures
JOINT_COLOURS = dict(
    zip(JOINT_LABELS, ("tab:green", "tab:olive", "tab:purple", "tab:orange"), strict=True)
)
"""(Lead?, Climb?) -> colour of the chase's track."""


def save(fig: plt.Figure, path: Path) -> None:
    """Write fig as PNG at path atomically, and release it."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)


def _bars(ax, groups: list[str], series: dict[str, list], alpha: float) -> None:
    """Grouped bars, one per regime, each a mean with its t interval over seeds."""
    width = 0.8 / max(len(series), 1)
    for k, (regime, per_group) in enumerate(series.items()):
        est = [mean_ci(v, alpha) for v in per_group]
        means = np.array([e.mean for e in est])
        err = np.nan_to_num(np.array([e.half_width for e in est]))
        pos = np.arange(len(groups)) + (k - (len(series) - 1) / 2) * width
        ax.bar(
            pos,
            means,
            width,
            yerr=err,
            capsize=3,
            label=regime,
            color=REGIME_COLOURS.get(regime, f"C{k}"),
        )
    ax.set_xticks(np.arange(len(groups)), groups)
    ax.axhline(0.0, color="black", lw=0.6)


def alignment(metrics: pd.DataFrame, concepts: list[str], alpha: float) -> plt.Figure:
    """Test causal alignment per concept and overall, baseline vs causal, one panel per head."""
    heads = list(dict.fromkeys(metrics["head"]))
    fig, axes = plt.subplots(
        1, len(heads), figsize=(4.2 * len(heads), 3.4), sharey=True, squeeze=False
    )
    groups = [*concepts, "mean"]
    cols = [*(f"cos_{c}" for c in concepts), "alignment"]
    for ax, head in zip(axes[0], heads, strict=True):
        part = metrics[metrics["head"] == head]
        series = {r: [g[c].dropna().to_numpy() for c in cols] for r, g in part.groupby("regime")}
        _bars(ax, groups, series, alpha)
        ax.set_title(head)
        ax.set_ylim(-1.0, 1.0)
    axes[0, 0].set_ylabel("test cos(Δâ_j, IE_j), active concepts")
    axes[0, -1].legend(loc="lower right")
    fig.suptitle(f"Causal concept alignment, mean ± {1 - alpha:.0%} CI over seeds", y=1.03)
    return fig


def deltas(table: pd.DataFrame, metrics: list[tuple[str, str]]) -> plt.Figure:
    """Causal - baseline per head of each (metric, label), with its interval (table: Δ rows)."""
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.4 * len(metrics), 3.0), squeeze=False)
    for ax, (metric, title) in zip(axes[0], metrics, strict=True):
        rows = table[table["metric"] == metric]
        err = np.nan_to_num((rows["high"] - rows["low"]).to_numpy() / 2.0)
        ax.bar(rows["head"], rows["mean"], yerr=err, capsize=3, color="tab:blue")
        ax.axhline(0.0, color="black", lw=0.6)
        ax.set_title(f"Δ {title}")
    fig.suptitle("Change due to the causal loss (causal - baseline, paired by seed)")
    fig.tight_layout()
    return fig


def training(histories: pd.DataFrame, panels: list[tuple[str, str]], warmup: int) -> plt.Figure:
    """Validation curves per head and regime (mean over seeds, band = min..max), warm-up marked."""
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.2), squeeze=False)
    heads = list(dict.fromkeys(histories["head"]))
    styles = dict(zip(heads, ("-", "--", ":", "-."), strict=False))
    for ax, (col, title) in zip(axes[0], panels, strict=True):
        for (head, regime), g in histories.groupby(["head", "regime"], sort=False):
            by_epoch = g.dropna(subset=[col]).groupby("epoch")[
                col
            ]  # a baseline's alignment is sparse
            mean = by_epoch.mean()
            ax.plot(
                mean.index,
                mean.to_numpy(),
                styles[head],
                color=REGIME_COLOURS.get(regime),
                label=f"{head} {regime}",
            )
            ax.fill_between(
                mean.index,
                by_epoch.min(),
                by_epoch.max(),
                color=REGIME_COLOURS.get(regime),
                alpha=0.12,
            )
        ax.axvline(warmup - 0.5, color="grey", ls="--", lw=1)
        ax.set_title(title)
        ax.set_xlabel("epoch")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Training curves on the validation split (dashed grey: alignment starts)")
    fig.tight_layout()
    return fig


def phi_mu(metrics: pd.DataFrame, alpha: float) -> plt.Figure:
    """Test interaction share phi_mu per head, baseline vs causal."""
    heads = list(dict.fromkeys(metrics["head"]))
    series = {
        r: [g.loc[g["head"] == h, "phi_mu"].to_numpy() for h in heads]
        for r, g in metrics.groupby("regime")
    }
    fig, ax = plt.subplots(figsize=(5.0, 3.2))
    _bars(ax, heads, series, alpha)
    ax.set_ylabel("test φ_μ = <IE_μ, TE> / |TE|²")
    ax.legend()
    ax.set_title(f"Interaction share, mean ± {1 - alpha:.0%} CI over seeds")
    return fig


H5_PANELS = (
    ("cos_da", "action: cos(dy, -Δâ_j)"),
    ("sign_da", "action: sign agreement with -Δâ_j"),
    ("outcome_agrees", "outcome: share with the concept's sign"),
)


def h5(cases: pd.DataFrame, alpha: float) -> plt.Figure:
    """H5: per head and regime, how well explanations predict in-flight interventions, mean ±
    the t interval over cases."""
    heads = list(dict.fromkeys(cases["head"]))
    fig, axes = plt.subplots(1, len(H5_PANELS), figsize=(4.4 * len(H5_PANELS), 3.4), squeeze=False)
    for ax, (col, title) in zip(axes[0], H5_PANELS, strict=True):
        series = {
            r: [g.loc[g["head"] == h, col].dropna().to_numpy() for h in heads]
            for r, g in cases.groupby("regime")
        }
        _bars(ax, heads, series, alpha)
        ax.set_title(title, fontsize=10)
    axes[0, 0].legend()
    fig.suptitle("H5: do explanations predict what an intervention on a concept does in flight?")
    fig.tight_layout()
    return fig


def h6(explained: pd.DataFrame, concepts: list[str]) -> plt.Figure:
    """H6: per concept, the distribution over counterfactuals of cos(Δâ_j, Δa_true) for each
    head, baseline beside causal (boxes: quartiles; whiskers: 1.5 IQR; a line at the mean)."""
    heads = list(dict.fromkeys(explained["head"]))
    fig, axes = plt.subplots(
        1, len(concepts), figsize=(3.8 * len(concepts), 3.4), sharey=True, squeeze=False
    )
    for ax, concept in zip(axes[0], concepts, strict=True):
        part = explained[explained["concept"] == concept]
        for k, regime in enumerate(("baseline", "causal")):
            values = [
                part.loc[(part["head"] == h) & (part["regime"] == regime), "cos_da"].dropna()
                for h in heads
            ]
            pos = np.arange(len(heads)) + (k - 0.5) * 0.38
            boxes = ax.boxplot(
                [v.to_numpy() if len(v) else [np.nan] for v in values],
                positions=pos,
                widths=0.34,
                patch_artist=True,
                showmeans=True,
                meanline=True,
                showfliers=False,
            )
            for box in boxes["boxes"]:
                box.set_facecolor(REGIME_COLOURS[regime])
                box.set_alpha(0.6)
            ax.plot([], [], color=REGIME_COLOURS[regime], lw=6, alpha=0.6, label=regime)
        ax.set_xticks(np.arange(len(heads)), heads)
        ax.axhline(0.0, color="black", lw=0.6)
        ax.set_title(concept, fontsize=10)
    axes[0, 0].set_ylabel("cos(Δâ_j, Δa_true)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("H6: do explanations agree with the expert's own counterfactuals?")
    fig.tight_layout()
    return fig


def track(flights: dict[str, pd.DataFrame], suptitle: str) -> plt.Figure:
    """3-D tracks of both aircraft, one panel per policy; the chase coloured by its active
    concepts (the wrapper's own scores), cone violations marked."""
    fig = plt.figure(figsize=(5.2 * len(flights), 5.0))
    for k, (title, f) in enumerate(flights.items()):
        ax = fig.add_subplot(1, len(flights), k + 1, projection="3d")
        ax.plot(
            f["lead_pos_e"], f["lead_pos_n"], -f["lead_pos_d"], color="black", lw=1.2, label="lead"
        )
        lead, climb = f["score_Lead_Lag"] > 0, f["score_Climb_Dive"] > 0
        for (is_lead, is_climb), colour in JOINT_COLOURS.items():
            sel = (lead == is_lead) & (climb == is_climb)
            ax.scatter(
                f.loc[sel, "chase_pos_e"],
                f.loc[sel, "chase_pos_n"],
                -f.loc[sel, "chase_pos_d"],
                s=3,
                color=colour,
                depthshade=False,
                label=f"chase: {joint_name(is_lead, is_climb)}",
            )
        out = ~f["in_cone"]
        ax.scatter(
            f.loc[out, "chase_pos_e"],
            f.loc[out, "chase_pos_n"],
            -f.loc[out, "chase_pos_d"],
            s=14,
            marker="x",
            color="red",
            lw=0.6,
            label="outside the cone",
        )
        ax.set_xlabel("east, ft")
        ax.set_ylabel("north, ft")
        ax.set_zlabel("height, ft")
        ax.set_title(f"{title}: in cone {f['in_cone'].mean():.1%} of flown steps", fontsize=10)
    ax.legend(fontsize=7, loc="upper left", markerscale=2)
    fig.suptitle(suptitle)
    return fig


def timeline(flights: dict[str, pd.DataFrame], cone, concepts: list[str]) -> plt.Figure:
    """Per policy, over one flight: the trail geometry against the cone, the wrapper's concept
    scores against the geometric labels, and cos(Δâ_j, IE_j) of the active concepts."""
    fig, axes = plt.subplots(
        3, len(flights), figsize=(4.8 * len(flights), 7.5), sharex=True, squeeze=False
    )
    for k, (title, f) in enumerate(flights.items()):
        t = f["t_s"].to_numpy()
        geo, score, cos = axes[:, k]
        geo.plot(t, f["aspect_deg"], color="black", lw=1, label="aspect, deg")
        geo.axhspan(cone.min_aspect_deg, cone.max_aspect_deg, color="grey", alpha=0.2)
        rng = geo.twinx()
        rng.plot(t, f["range_ft"], color="tab:brown", lw=1, label="range, ft")
        rng.axhspan(cone.min_range_ft, cone.max_range_ft, color="tab:brown", alpha=0.08)
        outside = ~f["in_cone"].to_numpy()
        geo.fill_between(
            t,
            0,
            1,
            where=outside,
            color="red",
            alpha=0.15,
            lw=0,
            transform=geo.get_xaxis_transform(),
            label="outside the cone",
        )
        geo.set_title(title, fontsize=10)
        geo.set_ylabel("aspect, deg (band grey)")
        rng.set_ylabel("range, ft", color="tab:brown")
        for col, label, colour in (
            ("score_Lead_Lag", "Lead (+) / Lag (-)", "tab:green"),
            ("score_Climb_Dive", "Climb (+) / Dive (-)", "tab:purple"),
        ):
            score.plot(t, f[col], color=colour, lw=1, label=f"score {label}")
        truth = f["concept_lead"].to_numpy(float) * 2 - 1
        lim = float(np.abs(f[["score_Lead_Lag", "score_Climb_Dive"]].to_numpy()).max() or 1.0)
        score.plot(
            t,
            truth * lim * 1.05,
            ".",
            ms=1.5,
            color="tab:green",
            alpha=0.5,
            label="geometric Lead/Lag",
        )
        score.axhline(0.0, color="black", lw=0.6)
        score.set_ylabel("concept score")
        for name in concepts:
            cos.plot(t, f[f"cos_{name}"], ".", ms=2, label=name)
        cos.set_ylim(-1.05, 1.05)
        cos.set_ylabel("cos(Δâ_j, IE_j), active j")
        cos.set_xlabel("time, s")
    axes[0, 0].legend(fontsize=7, loc="upper left")
    axes[1, 0].legend(fontsize=7, loc="lower left")
    axes[2, 0].legend(fontsize=7, loc="lower left", markerscale=3)
    fig.suptitle("Why the wrapper flew what it flew: geometry, concepts and their causal alignment")
    fig.tight_layout()
    return fig


def whatif(
    factual: pd.DataFrame,
    whatifs: dict[str, pd.DataFrame],
    windows: dict[str, tuple[float, float]],
    cone,
) -> plt.Figure:
    """Factual and what-if flights of one seed together: the tracks from above and in height,
    and range and aspect over time against the cone, each what-if's window shaded."""
    fig, axes = plt.subplots(2, 2, figsize=(11.0, 7.5))
    (plan, height), (rng, asp) = axes
    t = factual["t_s"].to_numpy()
    plan.plot(factual["lead_pos_e"], factual["lead_pos_n"], color="black", lw=1.2, label="lead")
    plan.plot(
        factual["chase_pos_e"],
        factual["chase_pos_n"],
        color="tab:blue",
        lw=1.2,
        label="chase, as flown",
    )
    height.plot(t, -factual["chase_pos_d"], color="tab:blue", lw=1.2)
    height.plot(t, -factual["lead_pos_d"], color="black", lw=1.0)
    rng.plot(t, factual["range_ft"], color="tab:blue", lw=1.2)
    asp.plot(t, factual["aspect_deg"], color="tab:blue", lw=1.2)
    for k, (name, f) in enumerate(whatifs.items()):
        colour = f"C{k + 1}"
        t0, t1 = windows[name]
        after = f["t_s"] >= t0
        plan.plot(
            f.loc[after, "chase_pos_e"],
            f.loc[after, "chase_pos_n"],
            color=colour,
            lw=1.0,
            ls="--",
            label=f"what-if {name}",
        )
        for ax, col, sign in (
            (height, "chase_pos_d", -1.0),
            (rng, "range_ft", 1.0),
            (asp, "aspect_deg", 1.0),
        ):
            ax.plot(f.loc[after, "t_s"], sign * f.loc[after, col], color=colour, lw=1.0, ls="--")
            ax.axvspan(t0, t1, color=colour, alpha=0.12, lw=0)
    rng.axhspan(cone.min_range_ft, cone.max_range_ft, color="grey", alpha=0.15)
    asp.axhspan(cone.min_aspect_deg, cone.max_aspect_deg, color="grey", alpha=0.15)
    plan.set_xlabel("east, ft")
    plan.set_ylabel("north, ft")
    plan.set_aspect("equal", adjustable="datalim")
    plan.legend(fontsize=7)
    height.set_ylabel("height, ft (lead black)")
    rng.set_ylabel("range, ft (cone grey)")
    asp.set_ylabel("aspect, deg (cone grey)")
    for ax in (height, rng, asp):
        ax.set_xlabel("time, s")
    fig.suptitle("What if: the flight as flown and with a concept swapped in (windows shaded)")
    fig.tight_layout()
    return fig
