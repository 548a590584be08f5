"""`make debrief`'s table: the what-if flights (data/README.md)."""

from __future__ import annotations

from pipeline.infra.artifacts import Column, Schema
from pipeline.tables.evaluate import FLIGHTS_SCHEMA

__all__ = ["WHATIF_SCHEMA"]

WHATIF_SCHEMA = Schema(
    "debrief/<run>/<flight>/<set>/whatif",
    (
        Column("whatif", "string", "the what-if, Concept@start_s:duration_s"),
        *FLIGHTS_SCHEMA.columns,
    ),
    target="debrief",
    nonempty=True,
)
"""The what-if flights of a debrief: eval/flights.parquet's columns, per what-if."""
