"""Artifact I/O every stage shares: table schemas, validated reads and atomic writes.

A file a stage writes appears under its final name only once it is complete: it is written to a
temporary sibling and renamed, so an interrupted stage never leaves a file Make takes as done.
Reads check the schema and raise ArtifactError with one line naming the file and the column.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

__all__ = [
    "ArtifactError",
    "Column",
    "Schema",
    "TableWriter",
    "atomic_path",
    "read_table",
    "require",
    "write_table",
]

_ARROW_TYPES = {
    "bool": pa.bool_(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float32": pa.float32(),
    "float64": pa.float64(),
    "string": pa.string(),
}


class ArtifactError(Exception):
    """A missing, incomplete or malformed artifact; the message is one line for the user."""


@dataclass(frozen=True)
class Column:
    """One documented column of a table."""

    name: str
    dtype: str
    """One of bool, int32, int64, float32, float64, string."""
    doc: str = ""
    nullable: bool = False
    """Whether NaN / null may appear."""

    def __post_init__(self) -> None:
        if self.dtype not in _ARROW_TYPES:
            raise ValueError(f"column {self.name}: unknown dtype {self.dtype!r}")


@dataclass(frozen=True)
class Schema:
    """A table's columns, in order; `target` is the Make target that writes the table."""

    name: str
    columns: tuple[Column, ...]
    target: str = ""

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.columns]

    @property
    def arrow(self) -> pa.Schema:
        return pa.schema([(c.name, _ARROW_TYPES[c.dtype], c.nullable) for c in self.columns])

    def empty(self) -> pd.DataFrame:
        """A table of this schema with no rows."""
        return self.arrow.empty_table().to_pandas()

    def to_arrow(self, df: pd.DataFrame, path: Path | str = "<table>") -> pa.Table:
        """df as an Arrow table of exactly this schema; ArtifactError if it does not fit."""
        self.check(df, path)
        return pa.Table.from_pandas(df[self.names], schema=self.arrow, preserve_index=False)

    def check(self, df: pd.DataFrame, path: Path | str) -> None:
        """Raise ArtifactError naming the first missing, mistyped or NaN-holding column."""
        for col in self.columns:
            if col.name not in df.columns:
                raise ArtifactError(f"{path}: missing column '{col.name}'{self._remake()}")
            series = df[col.name]
            if not _dtype_fits(series, col.dtype):
                raise ArtifactError(
                    f"{path}: column '{col.name}' is {series.dtype}, expected {col.dtype}"
                    f"{self._remake()}"
                )
            if not col.nullable and bool(series.isna().any()):
                raise ArtifactError(
                    f"{path}: column '{col.name}' holds NaN/null where none may be{self._remake()}"
                )

    def _remake(self) -> str:
        return f" (remake it: make {self.target})" if self.target else ""


def _dtype_fits(series: pd.Series, dtype: str) -> bool:
    kind = series.dtype
    if dtype == "bool":
        return pd.api.types.is_bool_dtype(kind)
    if dtype.startswith("int"):
        return pd.api.types.is_integer_dtype(kind) and not pd.api.types.is_bool_dtype(kind)
    if dtype.startswith("float"):
        return pd.api.types.is_float_dtype(kind)
    return pd.api.types.is_string_dtype(kind) or pd.api.types.is_object_dtype(kind)


@contextlib.contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary sibling of path; on success rename it to path, on failure delete it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_table(df: pd.DataFrame, path: Path | str, schema: Schema) -> None:
    """Write df (checked against schema) to path as parquet, atomically."""
    table = schema.to_arrow(df, path)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


class TableWriter:
    """Write a parquet file in row groups as data arrive; it appears at path only on success.

    Use as a context manager: an exception inside the block (Ctrl-C included) deletes the
    partial file and leaves any earlier file at path untouched.
    """

    def __init__(self, path: Path | str, schema: Schema) -> None:
        self.path, self.schema, self.rows = Path(path), schema, 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        os.close(fd)
        self._tmp = Path(name)
        self._writer = pq.ParquetWriter(self._tmp, schema.arrow)

    def write(self, df: pd.DataFrame) -> None:
        """Append df as one row group."""
        self._writer.write_table(self.schema.to_arrow(df, self.path))
        self.rows += len(df)

    def __enter__(self) -> TableWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self._writer.close()
            if exc_type is None:
                os.replace(self._tmp, self.path)
        finally:
            self._tmp.unlink(missing_ok=True)


def require(path: Path | str, target: str) -> Path:
    """path, or ArtifactError naming the Make target that makes it."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: not found (make {target} creates it)")
    return path


def read_table(
    path: Path | str, schema: Schema, columns: Sequence[str] | None = None
) -> pd.DataFrame:
    """The table at path, checked against schema (all columns, or just `columns`)."""
    path = require(path, schema.target)
    try:
        names = pq.read_schema(path).names
        wanted = list(columns) if columns is not None else schema.names
        missing = [c for c in wanted if c not in names]
        if missing:
            raise ArtifactError(f"{path}: missing column '{missing[0]}'{schema._remake()}")
        df = pq.read_table(path, columns=wanted).to_pandas()
    except (pa.ArrowException, OSError) as err:
        raise ArtifactError(
            f"{path}: not a complete parquet file ({type(err).__name__}){schema._remake()}"
        ) from None
    sub = Schema(schema.name, tuple(c for c in schema.columns if c.name in wanted), schema.target)
    sub.check(df, path)
    return df
