"""Artifact I/O every stage shares: table schemas, validated reads and atomic writes.

A file a stage writes appears under its final name only once it is complete: it is written to a
temporary sibling and renamed, so an interrupted stage never leaves a file Make takes as done.
Reads check the schema and raise ArtifactError with one line naming the file and the column.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

__all__ = [
    "ArtifactError",
    "Column",
    "Schema",
    "TableWriter",
    "atomic_path",
    "leftovers",
    "read_table",
    "reading",
    "replaced",
    "require",
    "staged_folder",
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
    """A missing, incomplete or malformed artifact; the message is one line for the user.

    `target` is the stage (Make target) that makes the file. The stage runner names the command
    that remakes it and marks that stage out of date, so that the command really remakes it.
    """

    def __init__(self, path: Path | str, problem: str, target: str = "", missing: bool = False):
        self.path, self.problem, self.target, self.missing = Path(path), problem, target, missing
        super().__init__(self.line())

    def line(self, command: str | None = None) -> str:
        """The message, naming `command` (default `make <target>`) as the remedy."""
        if not self.target:
            return f"{self.path}: {self.problem}"
        command = command or f"make {self.target}"
        verb = "make it" if self.missing else "remake it"
        return f"{self.path}: {self.problem} ({verb}: {command})"


@dataclass(frozen=True)
class Column:
    """One documented column of a table."""

    name: str
    dtype: str
    """One of bool, int32, int64, float32, float64, string."""
    doc: str = ""
    nullable: bool = False
    """Whether NaN / null may appear."""
    values: tuple[str, ...] | None = None
    """The allowed values of a categorical (string) column; None: any."""

    def __post_init__(self) -> None:
        if self.dtype not in _ARROW_TYPES:
            raise ValueError(f"column {self.name}: unknown dtype {self.dtype!r}")
        if self.values is not None and self.dtype != "string":
            raise ValueError(f"column {self.name}: allowed values need a string column")


@dataclass(frozen=True)
class Schema:
    """A table's columns, in order; `target` is the Make target that writes the table."""

    name: str
    columns: tuple[Column, ...]
    target: str = ""
    nonempty: bool = False
    """Whether a table without rows is malformed (a table every later stage needs rows of)."""
    key: tuple[str, ...] = ()
    """The columns whose values together name one row: a repeated key is malformed."""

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
        """Raise ArtifactError naming the first column that is missing, mistyped, holds NaN or
        inf where none may be, or a value outside its allowed ones; or the empty table."""
        if self.nonempty and len(df) == 0:
            raise ArtifactError(path, "has no rows", self.target)
        for col in self.columns:
            if col.name not in df.columns:
                raise ArtifactError(path, f"missing column '{col.name}'", self.target)
            problem = _column_problem(df[col.name], col)
            if problem:
                raise ArtifactError(path, f"column '{col.name}' {problem}", self.target)
        if self.key and len(df):
            repeated = df.duplicated(list(self.key))
            if bool(repeated.any()):
                first = df.loc[repeated, list(self.key)].iloc[0]
                named = ", ".join(f"{k} = {_plain(v)!r}" for k, v in first.items())
                raise ArtifactError(
                    path, f"holds the row {named} more than once (the key of a row)", self.target
                )

    def select(self, names: Sequence[str]) -> Schema:
        """The schema of just these columns."""
        cols = tuple(c for c in self.columns if c.name in set(names))
        key = self.key if set(self.key) <= set(names) else ()
        return Schema(self.name, cols, self.target, self.nonempty, key)


def _plain(value: object) -> object:
    """A numpy scalar as the Python value it holds (for a message)."""
    return value.item() if isinstance(value, np.generic) else value


def _column_problem(series: pd.Series, col: Column) -> str:
    """What is wrong with a column's data, or ''."""
    if not _dtype_fits(series, col.dtype):
        return f"is {series.dtype}, expected {col.dtype}"
    if not col.nullable and bool(series.isna().any()):
        return "holds NaN/null where none may be"
    if col.dtype.startswith("float") and bool(np.isinf(series.to_numpy(dtype=np.float64)).any()):
        return "holds inf"
    if col.values is not None:
        bad = sorted(set(series.dropna().unique()) - set(col.values))
        if bad:
            return f"holds {bad[0]!r}, not one of {', '.join(col.values)}"
    return ""


def _dtype_fits(series: pd.Series, dtype: str) -> bool:
    kind = series.dtype
    if dtype == "bool":
        return pd.api.types.is_bool_dtype(kind)
    if dtype.startswith("int"):
        return pd.api.types.is_integer_dtype(kind) and not pd.api.types.is_bool_dtype(kind)
    if dtype.startswith("float"):
        return pd.api.types.is_float_dtype(kind)
    return pd.api.types.is_string_dtype(kind) or pd.api.types.is_object_dtype(kind)


_REPLACED: list[Path] = []  # the files and folders this process has renamed into place


def replaced() -> list[Path]:
    """Every output this process has put in place so far (to say what an interrupt left)."""
    return list(_REPLACED)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _user_mode() -> int:
    """The mode a plain new file gets under this process's umask (mkstemp's is 0600)."""
    return 0o666 & ~_umask()


def _temporary(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    os.chmod(name, _user_mode())
    return Path(name)


def leftovers(path: Path | str) -> list[Path]:
    """What interrupted writes of path left beside it: temporary files (atomic_path,
    TableWriter) and staging or superseded folders (staged_folder)."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    return sorted(
        p for kind in ("tmp", "staging", "old") for p in path.parent.glob(f".{path.name}.*.{kind}")
    )


@contextlib.contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary sibling of path; on success rename it to path, on failure delete it."""
    path = Path(path)
    tmp = _temporary(path)
    try:
        yield tmp
        os.replace(tmp, path)
        _REPLACED.append(path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def staged_folder(folder: Path | str) -> Iterator[Path]:
    """Yield an empty staging folder beside `folder`; on success it replaces `folder` whole.

    A stage whose outputs are a folder of files writes them all here, so that an interrupted
    run leaves the folder as it was before the run, not half old and half new.
    """
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    for stale in leftovers(folder):
        shutil.rmtree(stale, ignore_errors=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".staging", dir=folder.parent))
    os.chmod(stage, 0o777 & ~_umask())
    try:
        yield stage
        old = folder.with_name(f".{folder.name}.{stage.name.split('.')[-2]}.old")
        if folder.exists():
            os.replace(folder, old)
        os.replace(stage, folder)
        _REPLACED.append(folder)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def write_table(
    df: pd.DataFrame,
    path: Path | str,
    schema: Schema,
    before_replace: Callable[[Path], None] | None = None,
) -> None:
    """Write df (checked against schema) to path as parquet, atomically (before_replace: as
    for TableWriter)."""
    table = schema.to_arrow(df, path)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
        if before_replace is not None:
            before_replace(tmp)


class TableWriter:
    """Write a parquet file in row groups as data arrive; it appears at path only on success.

    Use as a context manager: an exception inside the block (Ctrl-C included) deletes the
    partial file and leaves any earlier file at path untouched.
    """

    def __init__(
        self,
        path: Path | str,
        schema: Schema,
        before_replace: Callable[[Path], None] | None = None,
    ) -> None:
        """before_replace(tmp): called with the complete temporary file just before it is
        renamed into place (e.g. to record its hash first)."""
        self.path, self.schema, self.rows = Path(path), schema, 0
        self._before_replace = before_replace
        self._tmp = _temporary(self.path)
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
                if self.schema.nonempty and self.rows == 0:
                    raise ArtifactError(self.path, "would have no rows; nothing was written")
                if self._before_replace is not None:
                    self._before_replace(self._tmp)
                os.replace(self._tmp, self.path)
                _REPLACED.append(self.path)
        finally:
            self._tmp.unlink(missing_ok=True)


def require(path: Path | str, target: str) -> Path:
    """path, or ArtifactError naming the Make target that makes it."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(path, "not found", target, missing=True)
    return path


@contextlib.contextmanager
def reading(path: Path | str, target: str, what: str) -> Iterator[Path]:
    """Open-and-parse a file inside this block: any failure to read it becomes one ArtifactError
    ("not a complete <what>") naming the target that remakes it."""
    path = require(path, target)
    try:
        yield path
    except ArtifactError:
        raise
    except Exception as err:  # a damaged file fails in its reader's own way
        raise ArtifactError(path, f"not a complete {what} ({type(err).__name__})", target) from None


def read_table(
    path: Path | str, schema: Schema, columns: Sequence[str] | None = None
) -> pd.DataFrame:
    """The table at path, checked against schema (all columns, or just `columns`)."""
    wanted = list(columns) if columns is not None else schema.names
    with reading(path, schema.target, "parquet file") as path:
        names = pq.read_schema(path).names
        missing = [c for c in wanted if c not in names]
        if missing:
            raise ArtifactError(path, f"missing column '{missing[0]}'", schema.target)
        # One column per block, each freed from Arrow as it converts: the table is not held twice.
        df = pq.read_table(path, columns=wanted).to_pandas(split_blocks=True, self_destruct=True)
    schema.select(wanted).check(df, path)
    return df
