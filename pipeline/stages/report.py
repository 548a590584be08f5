"""Stage `report`: tables, figures and H1-H4 verdicts from the parquet files alone (`make report`).

Inputs: eval/metrics.parquet, eval/closed_loop.parquet, eval/flights.parquet, ccwnet/runs.parquet
and each run's history.parquet, expert/eval.parquet, label_balance.parquet and timings/*.parquet.
Outputs in <data>/report/ (built beside it and put in place whole): the PNG figures,
summary.parquet (every number of the tables, with its interval and test), REPORT.md (the Make
target, with the provenance of every stage) and config.json (the stage's provenance record).
Nothing is retrained or re-estimated: rerunning the stage redraws everything in seconds.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from pipeline.config import Profile
from pipeline.infra.artifacts import read_table, require, staged_folder, write_table
from pipeline.infra.cli import TIMING_SCHEMA, StageError, stage_main
from pipeline.infra.graph import STAGES
from pipeline.infra.provenance import read_profile, status, write_record
from pipeline.reporting.drawing import draw
from pipeline.reporting.markdown import headline, render
from pipeline.reporting.summary import Inputs, summarize
from pipeline.tables.ccwnet import RUNS_SCHEMA, history_schema
from pipeline.tables.evaluate import (
    CF_EXPLAINED_SCHEMA,
    CF_SENSITIVITY_SCHEMA,
    CLOSED_LOOP_SCHEMA,
    COUNTERFACTUALS_SCHEMA,
    FLIGHTS_SCHEMA,
    INTERVENTIONS_SCHEMA,
    METRICS_SCHEMA,
)
from pipeline.tables.expert import EVAL_SCHEMA
from pipeline.tables.labels import BALANCE_SCHEMA
from pipeline.tables.report import SUMMARY_SCHEMA

__all__ = ["build", "load_inputs", "main"]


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
        read_table(data / "eval" / "counterfactuals.parquet", COUNTERFACTUALS_SCHEMA),
        read_table(data / "eval" / "cf_explained.parquet", CF_EXPLAINED_SCHEMA),
        read_table(data / "eval" / "cf_sensitivity.parquet", CF_SENSITIVITY_SCHEMA),
    )


def build(profile: Profile, data: Path) -> Path:
    """Write the report of the data folder; returns the path of REPORT.md."""
    inputs = load_inputs(data)
    if inputs.flights.empty:
        raise StageError(
            f"{data / 'eval' / 'flights.parquet'}: no explained flights "
            f"(evaluate.explain_seeds names no trained seed; remake it: make evaluate)"
        )
    summary = summarize(inputs, profile.report.alpha)
    with staged_folder(data / "report") as out:
        seed = draw(inputs, summary, profile.report, out)
        write_table(summary, out / "summary.parquet", SUMMARY_SCHEMA)
        text = render(inputs, summary, profile, seed, data)
        (out / "REPORT.md").write_text(text)
        write_record(profile, profile, data, "report", staged=out)
    return data / "report" / "REPORT.md"


def show(profile: Profile, data: Path) -> None:
    path = require(data / "report" / "REPORT.md", "report")
    print(f"Report: {path}\n")
    print(headline(path))
    print("\nProvenance:")
    for stage in STAGES:
        print(f"  {status(profile, data, stage)}")


def main(argv: list[str] | None = None) -> None:
    stage_main(
        "report",
        __doc__.splitlines()[0],
        lambda profile, data: print(f"report: {build(profile, data)}"),
        show,
        argv,
    )


if __name__ == "__main__":
    main()
