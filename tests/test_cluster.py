"""The Ray backend of the job fan-out: the local backend's results, and one-line refusals."""

import os
import shutil
import socket
import subprocess
import sys

import pandas as pd
import pytest
import torch

from pipeline.infra import cluster
from pipeline.tables.ccwnet import RUNS_SCHEMA


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_backend_and_address_are_checked(monkeypatch):
    monkeypatch.setenv("PARALLEL", "")
    assert cluster.backend() == "local"
    monkeypatch.setenv("PARALLEL", "slurm")
    with pytest.raises(cluster.ClusterError, match="PARALLEL='slurm' is not a backend"):
        cluster.backend()
    with pytest.raises(cluster.ClusterError, match="is unreachable"):
        cluster._probe(f"127.0.0.1:{_free_port()}")  # nothing listens there
    with pytest.raises(cluster.ClusterError, match="not host:port"):
        cluster._probe("somewhere")
    with socket.socket() as listening:
        listening.bind(("127.0.0.1", 0))
        listening.listen()
        cluster._probe(f"ray://127.0.0.1:{listening.getsockname()[1]}")  # reachable: no error


def _stage(data, project, **env):
    """The smoke ccwnet stage on data, in the project, with env on top of ours (no RAY_ADDRESS)."""
    cmd = [
        sys.executable,
        "-m",
        "pipeline.stages",
        "ccwnet",
        "--profile",
        "smoke",
        "--data",
        str(data),
    ]
    ours = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    return subprocess.run(
        cmd, cwd=project, capture_output=True, text=True, timeout=600, env={**ours, **env}
    )


@pytest.mark.slow
def test_ray_backend_trains_the_local_backends_runs(project, smoke, tmp_path):
    pytest.importorskip("ray")
    data = tmp_path / "smoke"
    shutil.copytree(smoke, data, ignore=shutil.ignore_patterns("debrief", "eval", "report"))
    before = sorted(p.name for p in (data / "ccwnet").iterdir())

    bad = _stage(data, project, PARALLEL="ray", RAY_ADDRESS=f"127.0.0.1:{_free_port()}")
    assert bad.returncode != 0 and "ccwnet: error: RAY_ADDRESS=" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and "Traceback" not in bad.stderr
    assert sorted(p.name for p in (data / "ccwnet").iterdir()) == before  # nothing trained

    done = _stage(data, project, PARALLEL="ray")
    assert done.returncode == 0, done.stderr[-3000:]
    assert "(ray)" in done.stderr  # the progress bar of the Ray backend
    local = pd.read_parquet(smoke / "ccwnet" / "runs.parquet").drop(columns="seconds")
    remote = pd.read_parquet(data / "ccwnet" / "runs.parquet").drop(columns="seconds")
    assert list(remote.columns) == [c for c in RUNS_SCHEMA.names if c != "seconds"]
    pd.testing.assert_frame_equal(remote, local)
    for path in local["path"]:
        a = torch.load(smoke / path / "model.pt", weights_only=True)["state_dict"]
        b = torch.load(data / path / "model.pt", weights_only=True)["state_dict"]
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
