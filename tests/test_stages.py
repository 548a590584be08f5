"""The stages on the smoke profile, expert to evaluate, through their entry points."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline import rollout
from pipeline.artifacts import read_table
from pipeline.backbone import Backbone
from pipeline.config import get_profile, to_json
from pipeline.expert import EVAL_SCHEMA, TRAINING_SCHEMA

pytestmark = pytest.mark.slow
SMOKE = get_profile("smoke")


def _stage(module: str, data: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", f"pipeline.{module}", "--profile", "smoke", "--data", str(data)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory) -> Path:
    data = tmp_path_factory.mktemp("smoke")
    for module in ("expert", "rollout", "label", "train", "evaluate"):
        done = _stage(module, data)
        assert done.returncode == 0, done.stderr[-2000:]
    return data


def test_expert_outputs(smoke):
    out = smoke / "expert"
    assert json.loads((out / "config.json").read_text()) == json.loads(to_json(SMOKE))
    training = read_table(out / "training.parquet", TRAINING_SCHEMA)
    assert list(training["phase"].unique()) == ["bc", "dagger", "ppo"]
    assert training["timesteps"].is_monotonic_increasing
    evaluation = read_table(out / "eval.parquet", EVAL_SCHEMA)
    assert sorted(evaluation["policy"].unique()) == ["expert", "teacher"]
    assert len(evaluation) == 2 * SMOKE.expert.eval_episodes
    # The smoke expert need not fly well: only that it flies and is measured.
    assert evaluation["in_cone"].between(0.0, 1.0).all()


def test_rollouts_schema_and_consistency(smoke):
    df = rollout.read_rollouts(smoke / "rollouts.parquet")
    schema = rollout.rollout_schema(SMOKE.expert.latent_dim)
    assert list(df.columns) == schema.names
    assert df[[c for c in df.columns if c != "termination"]].notna().all().all()
    assert df["x_range"].dtype == np.float32 and df["episode"].dtype == np.int64
    assert len(df) >= SMOKE.rollouts.samples
    for _, ep in df.groupby("episode"):
        assert ep["step"].tolist() == list(range(len(ep)))
        assert (ep["termination"].iloc[:-1] == "").all() and ep["termination"].iloc[-1] != ""
        assert ep["terminated"].iloc[-1] or ep["truncated"].iloc[-1]
    bb = Backbone.load(smoke / "expert" / "policy.zip")
    x = df[[f"x_{n}" for n in rollout.OBSERVATION_NAMES]].to_numpy()
    z = df[[f"z_{i}" for i in range(bb.latent_dim)]].to_numpy()
    y = df[["y_pitch", "y_roll"]].to_numpy()
    np.testing.assert_allclose(bb.latent(x), z, atol=1e-6)
    np.testing.assert_allclose(bb.head(z), y, atol=1e-6)
    assert not np.allclose(df["a_pitch"], df["y_pitch"])  # action noise was flown


def test_same_seed_same_file(smoke, tmp_path):
    shutil.copytree(smoke / "expert", tmp_path / "expert")
    assert _stage("rollout", tmp_path).returncode == 0
    a = pd.read_parquet(smoke / "rollouts.parquet")
    b = pd.read_parquet(tmp_path / "rollouts.parquet")
    pd.testing.assert_frame_equal(a, b)


def test_interrupted_rollouts_leave_no_file(smoke, tmp_path, monkeypatch):
    shutil.copytree(smoke / "expert", tmp_path / "expert")
    calls = []

    def interrupted(flight):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(flight)

    real = rollout.episode_frame
    monkeypatch.setattr(rollout, "episode_frame", interrupted)
    with pytest.raises(KeyboardInterrupt):
        rollout.run(SMOKE, tmp_path)
    assert not (tmp_path / "rollouts.parquet").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_missing_expert_names_its_target(tmp_path):
    done = _stage("rollout", tmp_path)
    assert done.returncode == 1
    last = done.stderr.strip().splitlines()[-1]
    assert "policy.zip: not found (make expert" in last and "Traceback" not in done.stderr


def test_labels_key_every_rollout_row(smoke):
    from pipeline.label import BALANCE_SCHEMA, LABEL_SCHEMA

    labels = read_table(smoke / "labels.parquet", LABEL_SCHEMA)
    rows = rollout.read_rollouts(smoke / "rollouts.parquet", columns=["episode", "step"])
    pd.testing.assert_frame_equal(labels[["episode", "step"]], rows)
    assert set(labels["split"]) == {"train", "val", "test"}
    table = read_table(smoke / "label_balance.parquet", BALANCE_SCHEMA)
    assert table.groupby("split")["rows"].sum().sum() == len(labels)


def test_ccwnet_runs(smoke):
    from pipeline.train import RUNS_SCHEMA, history_schema, run_name

    runs = read_table(smoke / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    cfg = SMOKE.ccwnet
    assert len(runs) == len(cfg.heads) * 2 * len(cfg.seeds)
    assert set(runs["regime"]) == {"baseline", "causal"}
    for row in runs.itertuples():
        folder = smoke / row.path
        assert folder.name == run_name(row.head, row.regime, row.seed)
        history = read_table(folder / "history.parquet", history_schema())
        assert len(history) == cfg.train.epochs
        assert history["aligning"].tolist() == [
            e >= cfg.train.warmup_epochs for e in range(cfg.train.epochs)
        ]
        assert history["val_alignment"].iloc[-1] == pytest.approx(row.val_alignment)
        assert (folder / "model.pt").is_file() and (folder / "config.json").is_file()


def test_evaluate_agrees_with_the_stages_before_it(smoke):
    from pipeline.evaluate import CLOSED_LOOP_SCHEMA, METRICS_SCHEMA
    from pipeline.train import RUNS_SCHEMA

    metrics = read_table(smoke / "eval" / "metrics.parquet", METRICS_SCHEMA)
    runs = read_table(smoke / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    both = metrics.merge(runs, on=["head", "regime", "seed"])
    assert len(both) == len(runs)
    for name in ("mse", "acc_Lead_Lag", "acc_Climb_Dive", "alignment", "phi_mu"):
        np.testing.assert_allclose(both[name], both[f"test_{name}"], rtol=1e-6)
    loop = read_table(smoke / "eval" / "closed_loop.parquet", CLOSED_LOOP_SCHEMA)
    assert len(loop) == (len(runs) + 1) * SMOKE.expert.eval_episodes
    expert = loop[loop["head"] == "expert"].set_index("flight_seed")["in_cone"]
    stage = read_table(smoke / "expert" / "eval.parquet", EVAL_SCHEMA)
    mine = stage[stage["policy"] == "expert"].set_index("seed")["in_cone"]
    pd.testing.assert_series_equal(expert.sort_index(), mine.sort_index(), check_names=False)
