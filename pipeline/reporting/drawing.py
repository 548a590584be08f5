"""The report's figures, drawn from its inputs and summary into the report folder."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from pipeline.concepts import SPEC
from pipeline.config import ReportConfig
from pipeline.flying.explained import track_flight
from pipeline.infra.cli import StageError
from pipeline.reporting import figures
from pipeline.reporting.summary import TABLE3, Inputs

__all__ = ["draw"]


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
    panels = [
        ("val_alignment", "alignment"),
        ("val_mse", "MSE"),
        ("val_acc_Lead_Lag", "Acc-LL"),
        ("val_acc_Climb_Dive", "Acc-CD"),
    ]
    fig = figures.training(inputs.histories, panels, _warmup_epochs(inputs.histories))
    figures.save(fig, out / "training.png")
    figures.save(figures.phi_mu(inputs.metrics, alpha), out / "phi_mu.png")
    if not inputs.cases.empty:
        figures.save(figures.h5(inputs.cases, alpha), out / "h5.png")
    if not inputs.explained.empty:
        concepts = [c for c in SPEC.names if (inputs.explained["concept"] == c).any()]
        figures.save(figures.h6(inputs.explained, concepts), out / "h6.png")
    seed = _track_flight(inputs, cfg)
    shown = inputs.flights[
        (inputs.flights["regime"] == "causal") & (inputs.flights["flight_seed"] == seed)
    ]
    run_seed = int(shown["seed"].min())
    panels_by_head = {
        f"{h} causal s{run_seed}": g
        for h, g in shown[shown["seed"] == run_seed].groupby("head", sort=False)
    }
    figures.save(figures.track(panels_by_head, f"Held-out flight {seed}"), out / "track.png")
    fig = figures.timeline(panels_by_head, inputs.evaluated.env.cone, list(SPEC.names))
    figures.save(fig, out / "timeline.png")
    return seed
