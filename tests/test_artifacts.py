"""Artifact I/O: schema checks with one-line errors, atomic writes, row-group writing."""

import re

import numpy as np
import pandas as pd
import pytest

from pipeline.infra.artifacts import (
    ArtifactError,
    Column,
    Schema,
    TableWriter,
    read_table,
    write_table,
)

SCHEMA = Schema(
    "demo",
    (
        Column("episode", "int64"),
        Column("x", "float32"),
        Column("maybe", "float64", nullable=True),
        Column("ok", "bool"),
        Column("why", "string"),
    ),
    target="demo-target",
)


def _frame(n=5, start=0):
    return pd.DataFrame(
        {
            "episode": np.arange(start, start + n, dtype=np.int64),
            "x": np.linspace(0, 1, n, dtype=np.float32),
            "maybe": [np.nan] + [1.0] * (n - 1),
            "ok": np.arange(n) % 2 == 0,
            "why": ["a"] * n,
        }
    )


def test_round_trip_keeps_values_and_dtypes(tmp_path):
    path = tmp_path / "t.parquet"
    write_table(_frame(), path, SCHEMA)
    back = read_table(path, SCHEMA)
    pd.testing.assert_frame_equal(back, _frame(), check_dtype=False)
    assert back["x"].dtype == np.float32 and back["episode"].dtype == np.int64
    assert back["ok"].dtype == bool
    assert list(tmp_path.iterdir()) == [path]  # no temporary left behind


@pytest.mark.parametrize(
    ("mutate", "words"),
    [
        (lambda df: df.drop(columns="x"), "missing column 'x'"),
        (lambda df: df.assign(x=df["x"].astype(str)), "column 'x' is"),
        (lambda df: df.assign(episode=df["episode"].astype(float)), "column 'episode' is"),
        (lambda df: df.assign(x=np.float32(np.nan)), "column 'x' holds NaN"),
    ],
)
def test_bad_tables_get_one_line_errors_naming_file_and_column(tmp_path, mutate, words):
    path = tmp_path / "bad.parquet"
    mutate(_frame()).to_parquet(path)
    with pytest.raises(ArtifactError) as err:
        read_table(path, SCHEMA)
    message = str(err.value)
    assert words in message and str(path) in message and "\n" not in message
    assert "make demo-target" in message


def test_writing_a_bad_table_writes_nothing(tmp_path):
    path = tmp_path / "t.parquet"
    with pytest.raises(ArtifactError):
        write_table(_frame().drop(columns="why"), path, SCHEMA)
    assert list(tmp_path.iterdir()) == []


def test_truncated_and_missing_files(tmp_path):
    path = tmp_path / "t.parquet"
    write_table(_frame(), path, SCHEMA)
    path.write_bytes(path.read_bytes()[:-20])
    with pytest.raises(ArtifactError, match="not a complete parquet file"):
        read_table(path, SCHEMA)
    with pytest.raises(ArtifactError, match=r"not found \(make it: make demo-target"):
        read_table(tmp_path / "nope.parquet", SCHEMA)


def test_table_writer_row_groups_and_interruption(tmp_path):
    path = tmp_path / "t.parquet"
    with TableWriter(path, SCHEMA) as w:
        w.write(_frame(3))
        w.write(_frame(4, start=3))
    import pyarrow.parquet as pq

    assert pq.ParquetFile(path).metadata.num_row_groups == 2
    assert read_table(path, SCHEMA)["episode"].tolist() == list(range(7))
    before = path.read_bytes()
    with pytest.raises(KeyboardInterrupt), TableWriter(path, SCHEMA) as w:
        w.write(_frame(2))
        raise KeyboardInterrupt
    assert path.read_bytes() == before  # the earlier complete file is untouched
    assert list(tmp_path.iterdir()) == [path]


CATEGORICAL = Schema(
    "cats",
    (Column("split", "string", values=("train", "val", "test")), Column("v", "float64")),
    target="cats-target",
    nonempty=True,
)


@pytest.mark.parametrize(
    ("frame", "words"),
    [
        (pd.DataFrame({"split": ["train"], "v": [np.inf]}), "column 'v' holds inf"),
        (pd.DataFrame({"split": ["train"], "v": [-np.inf]}), "column 'v' holds inf"),
        (
            pd.DataFrame({"split": ["tarin"], "v": [1.0]}),
            "holds 'tarin', not one of train, val, test",
        ),
        (
            pd.DataFrame({"split": pd.Series([], dtype=str), "v": pd.Series([], dtype=float)}),
            "has no rows",
        ),
    ],
)
def test_inf_unknown_categories_and_empty_tables_are_refused(tmp_path, frame, words):
    path = tmp_path / "c.parquet"
    frame.to_parquet(path)
    with pytest.raises(ArtifactError) as exc:
        read_table(path, CATEGORICAL)
    assert words in str(exc.value) and str(path) in str(exc.value)
    assert "(remake it: make cats-target)" in str(exc.value)
    with pytest.raises(ArtifactError, match=words.split("(")[0][:12]):
        write_table(frame, tmp_path / "w.parquet", CATEGORICAL)  # nor can it be written
    assert not (tmp_path / "w.parquet").exists()


def test_files_get_the_users_mode_not_mkstemps(tmp_path):
    import os
    import stat

    path = tmp_path / "t.parquet"
    old = os.umask(0o022)
    try:
        write_table(_frame(), path, SCHEMA)
        with TableWriter(tmp_path / "w.parquet", SCHEMA) as writer:
            writer.write(_frame())
    finally:
        os.umask(old)
    for p in (path, tmp_path / "w.parquet"):
        assert stat.S_IMODE(p.stat().st_mode) == 0o644


def test_staged_folder_replaces_whole_or_not_at_all(tmp_path):
    from pipeline.infra.artifacts import leftovers, staged_folder

    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "old.txt").write_text("old")
    with pytest.raises(KeyboardInterrupt), staged_folder(folder) as stage:
        (stage / "new.txt").write_text("new")
        raise KeyboardInterrupt
    assert [p.name for p in folder.iterdir()] == ["old.txt"] and not leftovers(folder)
    with staged_folder(folder) as stage:
        (stage / "new.txt").write_text("new")
    assert [p.name for p in folder.iterdir()] == ["new.txt"] and not leftovers(folder)
    # What a killed run leaves (a staging folder, a temporary file) goes at the next run.
    (tmp_path / ".out.abc.staging").mkdir()
    (tmp_path / ".out.xyz.tmp").write_text("")
    assert len(leftovers(folder)) == 2
    with staged_folder(folder) as stage:
        (stage / "again.txt").write_text("again")
    assert [p.name for p in leftovers(folder)] == [".out.xyz.tmp"]  # files: the stage runner's


def test_peak_memory_counts_a_child_process_beside_the_parent():
    """A worker holding 1 GiB while the stage waits on it: the stage's own high-water mark
    misses it, the process tree's sum does not."""
    import subprocess
    import sys

    from pipeline.infra.memory import PeakMemory, tree_bytes

    # 1 GiB, so that the child stands out of what other processes' shared pages move this
    # process's proportional size by (the suite runs on two workers).
    hold = "b = bytearray(2**30); b[::4096] = b'x' * len(b[::4096]); import time; time.sleep(1.5)"
    alone = tree_bytes()
    with PeakMemory(interval_s=0.1) as memory:
        subprocess.run([sys.executable, "-c", hold], check=True)
    assert memory.peak_bytes - alone > 0.75 * 2**30
    assert memory.peak_gib == memory.peak_bytes / 2**30
    with PeakMemory(interval_s=0.1) as quiet:
        pass
    assert quiet.peak_bytes < alone + 100 * 2**20


def test_a_repeated_row_key_is_refused_on_read_and_write(tmp_path):
    keyed = Schema("keyed", SCHEMA.columns, target="demo-target", key=("episode", "why"))
    frame = _frame(4)
    frame.loc[3, "episode"] = 1  # (1, 'a') twice
    path = tmp_path / "k.parquet"
    frame.to_parquet(path)
    expected = "holds the row episode = 1, why = 'a' more than once (the key of a row)"
    with pytest.raises(ArtifactError, match=re.escape(expected)):
        read_table(path, keyed)
    with pytest.raises(ArtifactError, match="more than once"):
        write_table(frame, tmp_path / "w.parquet", keyed)
    assert not (tmp_path / "w.parquet").exists()
    assert len(read_table(path, keyed, columns=["episode", "x"])) == 4  # the key not read
    assert len(read_table(path, SCHEMA)) == 4  # no key, no check
