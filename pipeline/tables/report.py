"""Stage `report`'s table: the summary behind REPORT.md (data/README.md)."""

from __future__ import annotations

from ccwnet import HEADS
from pipeline.infra.artifacts import Column, Schema
from pipeline.tables.shared import EXPERT_RUN

__all__ = ["SUMMARY_SCHEMA"]

SUMMARY_SCHEMA = Schema(
    "report/summary",
    (
        Column("table", "string", "table3, table4, closed_loop, explained or h5"),
        Column(
            "head", "string", "cbm, capsule, attention, or expert", values=(*HEADS, EXPERT_RUN.head)
        ),
        Column(
            "row",
            "string",
            "baseline, causal, delta (causal - baseline), delta_expert "
            "(wrapper - expert, paired by flight) or expert",
        ),
        Column("metric", "string", "the metrics column summarised"),
        Column("mean", "float64", "mean over seeds (table3, table4) or flights (closed_loop)"),
        Column("low", "float64", "lower bound of the t interval (NaN when n < 2)", True),
        Column("high", "float64", "upper bound of the t interval (NaN when n < 2)", True),
        Column("n", "int64", "seeds, pairs or flights behind the mean"),
        Column("p", "float64", "two-sided paired t-test p (delta rows; NaN: no test run)", True),
    ),
    target="report",
)
