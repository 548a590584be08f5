"""The whole chain on the smoke profile through `make all`, in a temporary copy of the project."""

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import copy_chain, make, rerecord

from aircraft.hand_plans import HAND_PLANS
from aircraft.teacher import Teacher
from aircraft.trail_env import OBSERVATION_NAMES, SAFETY_NAMES, TrailEnv
from pipeline.flying.backbone import Backbone
from pipeline.flying.flights import episode_frame
from pipeline.infra.artifacts import read_table
from pipeline.infra.cli import TIMING_SCHEMA
from pipeline.overrides import to_json
from pipeline.profiles import get_profile
from pipeline.stages import rollouts
from pipeline.tables.expert import EVAL_SCHEMA, TRAINING_SCHEMA
from pipeline.tables.rollouts import read_rollouts, rollout_schema

pytestmark = pytest.mark.slow
SMOKE = get_profile("smoke")
ROOT = Path(__file__).parents[1]


def _one_line_error(exc: pytest.ExceptionInfo) -> str:
    message = str(exc.value.code)
    assert "\n" not in message and "Traceback" not in message
    return message


# ---------------------------------------------------------------- make all
def test_make_all_ends_with_the_report_path_and_headline(project, smoke):
    log = (project / "make_all.log").read_text()
    report = smoke / "report" / "REPORT.md"
    assert "Report: data/smoke/report/REPORT.md" in log
    assert "## Table 3: test split" in log and "**H1**" in log and "**H4**" in log
    text = report.read_text()
    for name in ("alignment", "deltas", "training", "phi_mu", "track", "timeline"):
        png = smoke / "report" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
        assert f"({name}.png)" in text
    timings = sorted(p.stem for p in (smoke / "timings").glob("*.parquet"))
    assert timings == ["ccwnet", "donors", "evaluate", "expert", "labels", "report", "rollouts"]
    peaks = {
        p.stem: read_table(p, TIMING_SCHEMA)["peak_gib"].item()
        for p in (smoke / "timings").glob("*.parquet")
    }
    # At least a python with torch loaded (~0.2 GiB), far below the machine's memory.
    assert all(0.1 < gib < 8.0 for gib in peaks.values()), peaks
    assert "| stage | minutes | peak memory (GiB) |" in text
    err = (project / "make_all.err").read_text()
    assert "Warning" not in err, "a warning in the smoke chain: " + err[-2000:]


def _touch(data: Path, *groups) -> None:
    """Make each group of files newer than everything in data and than the groups before it
    (explicit times: the clock behind a plain touch can be too coarse to order them)."""
    t = max(p.stat().st_mtime_ns for p in data.rglob("*") if p.is_file())
    for k, group in enumerate(groups, start=1):
        for path in group:
            os.utime(path, ns=(t + k * 10**9, t + k * 10**9))


def test_stages_are_file_targets(project, tmp_path):
    project = copy_chain(project, tmp_path)
    smoke = project / "data" / "smoke"
    report = "data/smoke/report/REPORT.md"
    assert make(project, "-q", report).returncode == 0  # everything is up to date
    _touch(smoke, [smoke / "labels.parquet"])  # touching the labels...
    plan = make(project, "-n", "all").stdout
    for later in ("stages donors ", "stages ccwnet ", "stages evaluate ", "stages report "):
        assert later in plan  # ... reruns everything after them
    for earlier in ("stages expert ", "stages rollouts ", "stages labels "):
        assert earlier not in plan  # ... and nothing before
    _touch(smoke, [smoke / "rollouts.parquet"])
    assert "stages labels " in make(project, "-n", "all").stdout


def test_report_alone_redraws_from_the_files(project, tmp_path, in_process):
    project = copy_chain(project, tmp_path)
    smoke = project / "data" / "smoke"
    before = (smoke / "report" / "summary.parquet").read_bytes()
    shutil.rmtree(smoke / "report")
    plan = make(project, "-n", "all").stdout.splitlines()
    assert any(line.endswith("stages report --profile smoke --data data/smoke") for line in plan)
    assert not any("stages evaluate" in line for line in plan)
    assert in_process("report", "--profile", "smoke", cwd=project).returncode == 0  # what Make runs
    assert (
        smoke / "report" / "summary.parquet"
    ).read_bytes() == before  # same inputs, same numbers


# ------------------------------------------------------------- each stage
def test_expert_outputs(smoke):
    out = smoke / "expert"
    assert json.loads((out / "config.json").read_text())["profile"] == json.loads(to_json(SMOKE))
    training = read_table(out / "training.parquet", TRAINING_SCHEMA)
    assert list(training["phase"].unique()) == ["bc", "dagger", "ppo"]
    assert training["timesteps"].is_monotonic_increasing
    ppo = training[training["phase"] == "ppo"]
    multipliers = ppo[[f"multiplier_{n}" for n in SAFETY_NAMES]]
    assert multipliers.notna().all().all() and (multipliers >= 0).all().all()
    # Each update's multipliers are the last one's after its dual step on the logged costs.
    costs = ppo[[f"cost_{n}" for n in SAFETY_NAMES]].to_numpy()
    lam, cfg_ppo = multipliers.to_numpy(), SMOKE.expert.ppo
    np.testing.assert_allclose(lam[0], cfg_ppo.multiplier_init)
    expected = np.maximum(
        0.0, lam[:-1] + cfg_ppo.multiplier_lr * (costs[:-1] - cfg_ppo.cost_limits)
    )
    np.testing.assert_allclose(lam[1:], expected)
    assert training["validation"].notna().sum() >= 2  # the warm start, then PPO checkpoints
    evaluation = read_table(out / "eval.parquet", EVAL_SCHEMA)
    cfg = SMOKE.expert
    per_policy = cfg.eval_episodes + len(HAND_PLANS) * cfg.hand_plan_seeds
    assert evaluation["policy"].value_counts().to_dict() == dict.fromkeys(
        ("planner", "teacher", "paper_teacher", "expert"), per_policy
    )
    hand = evaluation[evaluation["plan"] != "generated"]
    assert set(hand["plan"]) == set(HAND_PLANS)
    # The same flights for every policy: generated plans on the held-out seeds, then each plan.
    keys = {
        p: sorted(zip(g["plan"], g["seed"], strict=True)) for p, g in evaluation.groupby("policy")
    }
    assert keys["planner"] == keys["teacher"] == keys["paper_teacher"] == keys["expert"]
    # paper_teacher is the reactive teacher flown with the paper's fixed throttle.
    assert SMOKE.env.chase_autothrottle
    fixed = replace(SMOKE.env, chase_autothrottle=False)
    first = evaluation[
        (evaluation["policy"] == "paper_teacher") & (evaluation["plan"] == "generated")
    ].iloc[0]
    env, teacher = TrailEnv(fixed), Teacher(fixed)  # flown here by hand, not by the pipeline
    _, info = env.reset(seed=int(first["seed"]))
    steps = in_cone = 0
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(teacher.act(info))
        steps, in_cone, done = steps + 1, in_cone + bool(info["in_cone"]), terminated or truncated
    assert in_cone / fixed.max_steps == first["in_cone"] and steps == first["steps"]
    # The smoke expert need not fly well: only that it flies and is measured.
    assert evaluation["in_cone"].between(0.0, 1.0).all()


def test_the_student_sees_only_observations(smoke):
    bb = Backbone.load(smoke / "expert" / "policy.zip", SMOKE.expert)
    x = np.zeros((1, len(OBSERVATION_NAMES)), np.float32)
    assert bb.head(bb.latent(x)).shape == (1, 2)
    with pytest.raises(ValueError):  # one value more (say, a peek at the plan) does not fit
        bb.latent(np.zeros((1, len(OBSERVATION_NAMES) + 1), np.float32))


def test_rollouts_schema_and_consistency(smoke):
    df = read_rollouts(smoke / "rollouts.parquet")
    schema = rollout_schema(SMOKE.latent_width)
    assert list(df.columns) == schema.names
    assert df[[c for c in df.columns if c != "termination"]].notna().all().all()
    assert df["x_range"].dtype == np.float32 and df["episode"].dtype == np.int64
    assert len(df) >= SMOKE.rollouts.samples
    for _, ep in df.groupby("episode"):
        assert ep["step"].tolist() == list(range(len(ep)))
        assert (ep["termination"].iloc[:-1] == "").all() and ep["termination"].iloc[-1] != ""
        assert ep["terminated"].iloc[-1] or ep["truncated"].iloc[-1]
    bb = Backbone.load(smoke / "expert" / "policy.zip", SMOKE.expert, SMOKE.rollouts.latent_layers)
    assert bb.latent_dim == SMOKE.latent_width
    x = df[[f"x_{n}" for n in OBSERVATION_NAMES]].to_numpy()
    z = df[[f"z_{i}" for i in range(bb.latent_dim)]].to_numpy()
    y = df[["y_pitch", "y_roll"]].to_numpy()
    np.testing.assert_allclose(bb.latent(x), z, atol=1e-6)
    np.testing.assert_allclose(bb.head(z), y, atol=1e-6)
    assert not np.allclose(df["a_pitch"], df["y_pitch"])  # action noise was flown


def test_interrupted_rollouts_leave_no_file(smoke, tmp_path, monkeypatch):
    shutil.copytree(smoke / "expert", tmp_path / "expert")
    calls = []

    def interrupted(flight):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(flight)

    real = episode_frame
    monkeypatch.setattr(rollouts, "episode_frame", interrupted)
    with pytest.raises(KeyboardInterrupt):
        rollouts.run(SMOKE, tmp_path)
    assert not (tmp_path / "rollouts.parquet").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_missing_expert_names_its_target(tmp_path, in_process):
    done = in_process("rollouts", "--profile", "smoke", "--data", str(tmp_path), cwd=ROOT)
    assert done.returncode == 1
    last = done.stderr.strip().splitlines()[-1]
    assert (
        "policy.zip: not found (make it: python -m pipeline.stages expert --profile smoke" in last
    )
    assert "Traceback" not in done.stderr


def test_labels_key_every_rollout_row(smoke):
    from pipeline.tables.labels import BALANCE_SCHEMA, LABEL_SCHEMA

    labels = read_table(smoke / "labels.parquet", LABEL_SCHEMA)
    rows = read_rollouts(smoke / "rollouts.parquet", columns=["episode", "step"])
    pd.testing.assert_frame_equal(labels[["episode", "step"]], rows)
    assert set(labels["split"]) == {"train", "val", "test"}
    table = read_table(smoke / "label_balance.parquet", BALANCE_SCHEMA)
    assert table.groupby("split")["rows"].sum().sum() == len(labels)


def test_ccwnet_runs(smoke):
    from pipeline.tables.ccwnet import RUNS_SCHEMA, history_schema
    from pipeline.tables.shared import RunKey

    runs = read_table(smoke / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    cfg = SMOKE.ccwnet
    assert len(runs) == len(cfg.heads) * 2 * len(cfg.seeds)
    assert set(runs["regime"]) == {"baseline", "causal"}
    for row in runs.itertuples():
        folder = smoke / row.path
        assert folder.name == RunKey(row.head, row.regime, row.seed).name
        history = read_table(folder / "history.parquet", history_schema())
        assert len(history) == cfg.train.epochs
        assert history["aligning"].tolist() == [
            e >= cfg.train.warmup_epochs for e in range(cfg.train.epochs)
        ]
        aligning = history[history["aligning"]]
        kept = aligning.loc[aligning["val_objective"].idxmin()]  # the profile keeps the best
        assert row.epoch == kept["epoch"]
        assert kept["val_alignment"] == pytest.approx(row.val_alignment)
        assert (folder / "model.pt").is_file() and (folder / "config.json").is_file()


def test_donors_sit_in_the_flipped_group(smoke):
    """donors.parquet against labels.parquet by hand."""
    from pipeline.concepts import TREATMENT_COLUMNS
    from pipeline.tables.donors import donor_columns, donors_schema, read_donors
    from pipeline.tables.splits import load_split

    pool = SMOKE.ccwnet.train.pool_size
    table = read_table(smoke / "donors" / "donors.parquet", donors_schema(pool))
    labels = pd.read_parquet(smoke / "labels.parquet")
    codes = {
        split: (
            labels.loc[labels["split"] == split, list(TREATMENT_COLUMNS)].to_numpy(int) * [1, 2]
        ).sum(axis=1)
        for split in ("train", "val", "test")
    }
    folds = table[table["split"] == "train"].set_index("row")["fold"]
    for p, pair in enumerate(("Lead_Lag", "Climb_Dive")):
        for swap in ("single", "both"):
            donors = table[donor_columns(pair, swap, pool)].to_numpy()
            query = np.array(
                [codes[s][r] for s, r in zip(table["split"], table["row"], strict=True)]
            )
            assert (codes["train"][donors] == (query ^ (1 << p))[:, None]).all()
            train = (table["split"] == "train").to_numpy()
            other = folds.reindex(donors[train].ravel()).to_numpy().reshape(donors[train].shape)
            assert (other == 1 - table.loc[train, "fold"].to_numpy()[:, None]).all()  # cross-fitted
    splits = load_split(smoke)
    donors = read_donors(smoke, splits, pool)
    assert len(donors.val.single[0]) == len(splits["val"]) == (table["split"] == "val").sum()
    # The stage rerun on the same inputs gives the same tables: tests/test_hardening.py's
    # corrupt-input matrix remakes every stage and compares every table and model.


@pytest.mark.parametrize(
    "per_read", [64, 3]
)  # 3: the latent and covariates in several parts, one short
def test_the_splits_are_the_rows_of_the_tables_by_hand(smoke, per_read, monkeypatch):
    from pipeline.concepts import LABELLED_COLUMNS, TREATMENT_COLUMNS
    from pipeline.tables import splits as module
    from pipeline.tables.splits import X_COLUMNS, Y_COLUMNS, load_split

    monkeypatch.setattr(module, "_COLUMNS_PER_READ", per_read)
    rollouts, labels = (
        pd.read_parquet(smoke / "rollouts.parquet"),
        pd.read_parquet(smoke / "labels.parquet"),
    )
    z_cols = [c for c in rollouts.columns if c.startswith("z_")]
    splits = load_split(smoke)
    for name, data in splits.items():
        rows = (labels["split"] == name).to_numpy()
        for got, frame, cols in (
            (data.z, rollouts, z_cols),
            (data.x, rollouts, X_COLUMNS),
            (data.y, rollouts, Y_COLUMNS),
            (data.treatment, labels, TREATMENT_COLUMNS),
            (data.labelled, labels, LABELLED_COLUMNS),
        ):
            np.testing.assert_array_equal(
                got.numpy(), frame.loc[rows, list(cols)].to_numpy(got.numpy().dtype)
            )
            assert (
                got.is_contiguous()
            )  # row-major: minibatches gather rows (the frame is column-major)
    assert sum(len(d) for d in splits.values()) == len(rollouts)


def test_both_regimes_go_on_from_one_warm_up(smoke):
    from pipeline.tables.ccwnet import history_schema

    cfg = SMOKE.ccwnet
    for head in cfg.heads:
        for seed in cfg.seeds:
            first = [
                read_table(
                    smoke / "ccwnet" / f"{head}-{regime}-s{seed}" / "history.parquet",
                    history_schema(),
                ).iloc[: cfg.train.warmup_epochs]
                for regime in ("baseline", "causal")
            ]
            # The wall-clock seconds too: the very same epochs, not two runs of them.
            pd.testing.assert_frame_equal(*first, check_exact=True)
            warm = smoke / "ccwnet" / "warmup" / f"{head}-s{seed}" / "checkpoints"
            assert (warm / f"epoch{cfg.train.warmup_epochs:03d}.pt").is_file()


def test_evaluate_agrees_with_the_stages_before_it(smoke):
    from pipeline.tables.ccwnet import RUNS_SCHEMA
    from pipeline.tables.evaluate import CLOSED_LOOP_SCHEMA, METRICS_SCHEMA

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
    mine = stage[(stage["policy"] == "expert") & (stage["plan"] == "generated")]
    mine = mine.set_index("seed")["in_cone"]
    pd.testing.assert_series_equal(expert.sort_index(), mine.sort_index(), check_names=False)


def test_flights_explain_every_step_of_the_closed_loop(smoke):
    """flights.parquet re-derived independently: re-fly one flight, relabel it, re-explain it."""
    import torch

    from ccwnet.explain import final_references
    from pipeline.concepts import SPEC, label
    from pipeline.flying.flights import FlightPool, Sortie
    from pipeline.flying.wrapped import WrappedPolicy
    from pipeline.tables.evaluate import CLOSED_LOOP_SCHEMA, FLIGHTS_SCHEMA
    from pipeline.tables.splits import load_split

    flights = read_table(smoke / "eval" / "flights.parquet", FLIGHTS_SCHEMA)
    loop = read_table(smoke / "eval" / "closed_loop.parquet", CLOSED_LOOP_SCHEMA)
    keys = ["head", "regime", "seed", "flight_seed"]
    steps = flights.groupby(keys).size().rename("n").reset_index().merge(loop, on=keys)
    assert len(steps) == 6 * SMOKE.expert.eval_episodes and (steps["n"] == steps["steps"]).all()
    # IE only where the geometric label makes a concept active; cos NaN elsewhere, and on the
    # steps where a pair is unlabelled (level flight: no alignment score).
    complete = flights["labelled_lead"] & flights["labelled_climb"]
    assert (
        complete.any()
        and (
            flights["labelled_climb"]
            == (flights["flight_path_deg"].abs() > SMOKE.labels.climb_deadband_deg)
        ).all()
    )
    for name, first, col in (
        ("Lead", True, "concept_lead"),
        ("Lag", False, "concept_lead"),
        ("Climb", True, "concept_climb"),
        ("Dive", False, "concept_climb"),
    ):
        inactive = flights[col] != first
        assert (flights.loc[inactive, [f"ie_{name}_pitch", f"ie_{name}_roll"]] == 0).all().all()
        assert flights.loc[inactive | ~complete, f"cos_{name}"].isna().all()
        assert flights.loc[~inactive & complete, f"cos_{name}"].notna().all()

    # The capsule causal run's flights, flown again, labelled again, explained again together
    # (as the stage does: the Monte Carlo draws depend on the whole batch).
    one = flights[(flights["head"] == "capsule") & (flights["regime"] == "causal")]
    bb = Backbone.load(smoke / "expert" / "policy.zip", SMOKE.expert, SMOKE.rollouts.latent_layers)
    policy = WrappedPolicy.load(bb, smoke / "ccwnet" / "capsule-causal-s0" / "model.pt")
    seeds = sorted(one["flight_seed"].unique())
    with FlightPool(SMOKE.env, 1) as pool:
        flown = list(pool.map([Sortie(seed=int(s), backbone=policy) for s in seeds]))
    trace = {k: np.concatenate([f.trace[k] for f in flown]) for k in ("flown", "chase", "obs")}
    np.testing.assert_array_equal(trace["flown"][:, 0], one["a_pitch"].to_numpy())
    np.testing.assert_array_equal(trace["chase"][:, 0], one["chase_pos_n"].to_numpy())
    labels = pd.concat([label(episode_frame(f), SMOKE.labels.lead_rule) for f in flown])
    np.testing.assert_array_equal(labels["concept_lead"], one["concept_lead"])
    refs = final_references(policy.model, policy.config, load_split(smoke)["train"])
    treatment = one[["concept_lead", "concept_climb"]].to_numpy()
    ex = policy.explain(
        trace["obs"], treatment, refs, torch.Generator().manual_seed(policy.config.seed)
    )
    for j, name in enumerate(SPEC.names):
        np.testing.assert_allclose(one[f"da_{name}_roll"], ex.effects[:, j, 1].numpy(), atol=1e-6)
        np.testing.assert_allclose(one[f"ie_{name}_pitch"], ex.ie[:, j, 0].numpy(), atol=1e-6)
        np.testing.assert_allclose(one[f"len_{name}"], ex.lengths[:, j].numpy(), atol=1e-6)


def test_report_numbers_equal_a_recomputation_from_metrics(smoke):
    from pipeline.tables.evaluate import METRICS_SCHEMA
    from pipeline.tables.report import SUMMARY_SCHEMA

    metrics = read_table(smoke / "eval" / "metrics.parquet", METRICS_SCHEMA)
    summary = read_table(smoke / "report" / "summary.parquet", SUMMARY_SCHEMA)
    text = (smoke / "report" / "REPORT.md").read_text()
    for (head, regime), g in metrics.groupby(["head", "regime"]):
        means = g[
            ["mse", "acc_Lead_Lag", "acc_Climb_Dive", "acc_all_Climb_Dive", "alignment"]
        ].mean()
        mine = summary[
            (summary["table"] == "table3") & (summary["head"] == head) & (summary["row"] == regime)
        ].set_index("metric")["mean"]
        np.testing.assert_allclose(mine[means.index], means.to_numpy(), rtol=1e-12)
        # One seed: the cells are the plain means.
        row = (
            f"| {head} | {regime} | {means['mse']:.4f} | {means['acc_Lead_Lag']:.3f} | "
            f"{means['acc_Climb_Dive']:.3f} | {means['acc_all_Climb_Dive']:.3f} | "
            f"{means['alignment']:.3f} |"
        )
        assert row in text
    for _, g in metrics.groupby("head"):
        b, c = (g[g["regime"] == r].set_index("seed")["alignment"] for r in ("baseline", "causal"))
        assert f"{(c - b).mean():+.3f} (no test, n=1 < 3)" in text


# ------------------------------------------------------------- robustness
def _corrupt(path: Path, how: str) -> None:
    df = pd.read_parquet(path)
    if how == "missing":
        df = df.drop(columns=["alignment"])
    elif how == "mistyped":
        df["seed"] = df["seed"].astype(float)
    elif how == "nan":
        df.loc[df.index[0], "mse"] = np.nan
    if how == "truncated":
        path.write_bytes(path.read_bytes()[:-200])
    else:
        df.to_parquet(path)


@pytest.mark.parametrize(
    ("how", "expected"),
    [
        ("missing", "missing column 'alignment'"),
        ("mistyped", "column 'seed'"),
        ("nan", "column 'mse' holds NaN"),
        ("truncated", "not a complete parquet file"),
        ("deleted", "not found (make it: python -m pipeline.stages evaluate --profile smoke"),
    ],
)
def test_bad_input_stops_the_report_with_one_line(smoke, tmp_path, how, expected):
    """The report's own reads (with the record's hash check out of the way: the file's record
    agrees with it) name the file and the column."""
    from pipeline.stages import report

    data = tmp_path / "smoke"
    shutil.copytree(smoke, data)
    before = (data / "report" / "REPORT.md").read_bytes()
    target = data / "eval" / "metrics.parquet"
    if how == "deleted":
        target.unlink()
    else:
        _corrupt(target, how)
    rerecord(data, target)
    with pytest.raises(SystemExit) as exc:
        report.main(["--profile", "smoke", "--data", str(data)])
    message = _one_line_error(exc)
    assert str(target) in message and expected in message
    assert (data / "report" / "REPORT.md").read_bytes() == before  # outputs untouched


def test_bad_runs_table_stops_evaluate_before_any_flight(smoke, tmp_path):
    from pipeline.stages import evaluate

    data = tmp_path / "smoke"
    shutil.copytree(smoke, data)
    before = {p.name: p.read_bytes() for p in (data / "eval").iterdir()}
    runs = data / "ccwnet" / "runs.parquet"
    df = pd.read_parquet(runs)
    df["test_mse"] = df["test_mse"].astype(str)
    df.to_parquet(runs)
    rerecord(data, runs)
    with pytest.raises(SystemExit) as exc:
        evaluate.main(["--profile", "smoke", "--data", str(data)])
    assert "runs.parquet" in _one_line_error(exc) and "test_mse" in str(exc.value.code)
    assert {p.name: p.read_bytes() for p in (data / "eval").iterdir()} == before


def test_ctrl_c_in_evaluate_leaves_no_partial_output(smoke, tmp_path):
    data = tmp_path / "smoke"
    shutil.copytree(smoke, data, ignore=shutil.ignore_patterns("eval", "report"))
    cmd = [
        sys.executable,
        "-m",
        "pipeline.stages.evaluate",
        "--profile",
        "smoke",
        "--data",
        str(data),
    ]
    # SIGINT at its default, even when the suite itself runs in the background (where the
    # shell starts it ignored, and Python then installs no KeyboardInterrupt handler).
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    seen, deadline = b"", time.monotonic() + 120
    while b"evaluate: flights" not in seen and time.monotonic() < deadline:
        chunk = os.read(proc.stderr.fileno(), 4096)  # wait until the flights have started
        assert chunk, f"evaluate ended before its flights: {seen.decode()[-2000:]}"
        seen += chunk
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err.decode()[-3000:]
    assert "evaluate: interrupted" in err.decode() and "Traceback" not in err.decode()
    left = list((data / "eval").rglob("*")) if (data / "eval").exists() else []
    assert not [p for p in left if p.suffix in (".parquet", ".tmp")], left
    assert not list(data.glob(".eval.*")), "a staging folder was left behind"


def test_later_stages_learn_how_earlier_ones_ran_from_their_files(smoke, tmp_path):
    """evaluate and report read the task, the held-out seeds, the latent layers and the lead
    rule from what the expert, rollouts and labels stages recorded, not from the profile they
    are run with now."""
    from dataclasses import replace

    from pipeline.reporting.drawing import _warmup_epochs
    from pipeline.stages import evaluate, report

    other = replace(
        SMOKE,
        env=replace(SMOKE.env, episode_s=99.0),
        expert=replace(SMOKE.expert, eval_episodes=7, held_out_seed=20_000),
        rollouts=replace(SMOKE.rollouts, latent_layers=(-1,)),
        labels=replace(SMOKE.labels, lead_rule="line_of_sight"),
    )
    assert SMOKE.rollouts.latent_layers != (-1,)  # else the check below proves nothing
    resolved, seeds = evaluate.resolve(other, smoke)
    assert resolved.env == SMOKE.env and resolved.labels.lead_rule == SMOKE.labels.lead_rule
    assert resolved.rollouts.latent_layers == SMOKE.rollouts.latent_layers
    assert seeds == [SMOKE.expert.held_out_seed + i for i in range(SMOKE.expert.eval_episodes)]
    assert resolved.evaluate == other.evaluate  # its own settings are today's
    inputs = report.load_inputs(smoke)
    assert inputs.evaluated.env == SMOKE.env
    assert _warmup_epochs(inputs.histories) == SMOKE.ccwnet.train.warmup_epochs
    # The report built under the other profile still tells the flights as they were flown.
    data = tmp_path / "smoke"
    shutil.copytree(smoke, data)
    text = report.build(replace(other, name="other"), data).read_text()
    assert "profile `smoke`" in text and f"held-out {SMOKE.env.episode_s:g}-second flights" in text


def test_make_venv_needs_python_3_11(tmp_path):
    done = subprocess.run(
        ["make", "-C", str(ROOT), "venv", f"VENV={tmp_path}/venv", "PYTHON_BOOT=false"],
        capture_output=True,
        text=True,
    )
    assert done.returncode != 0 and not (tmp_path / "venv").exists()
    lines = [line for line in done.stderr.splitlines() if not line.startswith(("make:", "make["))]
    assert len(lines) == 1 and "needs Python 3.11" in lines[0]


def test_a_set_run_never_writes_into_its_profiles_own_folder(project, in_process):
    """`--set` data go to data/<profile>+<what changed> (a whole chain there, interrupted and
    recovered: tests/test_hardening.py); naming the profile's own folder is refused."""
    refused = in_process(
        "report",
        "--profile",
        "smoke",
        "--set",
        "report.alpha=0.1",
        "--data",
        "data/smoke",
        cwd=project,
    )
    assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1
    assert "never into the smoke profile's data/smoke" in refused.stderr


def test_make_list_shows_the_stages_and_what_each_data_folder_holds(
    project, smoke, tmp_path, monkeypatch, capsys
):
    from pipeline.reporting.listing import listing

    root = tmp_path / "data"
    shutil.copytree(smoke, root / "smoke")
    (root / "smoke" / "debrief" / "cbm-causal-s0" / "10001" / "as-flown").mkdir(
        parents=True, exist_ok=True
    )
    (root / "smoke" / "debrief" / "cbm-causal-s0" / "10001" / "as-flown" / "debrief.md").write_text(
        "# x\n"
    )
    (root / "stray").mkdir()  # no stamps: not a data folder
    text = listing(root)
    for stage in (
        "expert",
        "rollouts",
        "labels",
        "donors",
        "ccwnet",
        "evaluate",
        "report",
        "debrief",
    ):
        assert re.search(rf"^  {stage} +\w", text, re.M), stage
    assert f"{root / 'smoke'}/ (make ... PROFILE=smoke)" in text and "stray" not in text
    assert all(f"  {s:<9} current" in text for s in ("expert", "ccwnet", "report")), text
    runs = pd.read_parquet(smoke / "ccwnet" / "runs.parquet")
    assert f"runs: {len(runs)}, <head>-<regime>-s<seed> for head cbm, capsule, attention" in text
    flights = pd.read_parquet(smoke / "eval" / "flights.parquet")
    seeds = ", ".join(str(s) for s in sorted(flights["flight_seed"].unique()))
    assert (
        f"held-out flights {seeds}" in text
        and "debriefs: cbm-causal-s0 flight 10001 (as-flown)" in text
    )
    assert "No data yet" in listing(tmp_path / "empty")
    listed = make(project, "list")
    assert listed.returncode == 0 and "data/smoke/ (make ... PROFILE=smoke)" in listed.stdout
    # `python -m pipeline.stages --help` (run from an installed wheel: tests/test_packaging.py)
    from pipeline.stages.__main__ import main

    monkeypatch.chdir(project)
    monkeypatch.setattr(sys, "argv", ["pipeline.stages", "--help"])
    capsys.readouterr()
    main()
    helped = capsys.readouterr().out
    assert "usage: python -m pipeline.stages <stage>" in helped and "data/smoke/" in helped
    monkeypatch.setattr(sys, "argv", ["pipeline.stages", "--hepl"])
    with pytest.raises(SystemExit) as wrong:
        main()
    assert wrong.value.code == 2 and "no stage '--hepl'; the stages:" in capsys.readouterr().err


def test_check_reproduction_names_the_first_artifact_and_round_that_differ(smoke, tmp_path, capsys):
    from pipeline.reporting import reproduction

    ref = tmp_path / "ref.json"
    reproduction.main(
        ["--profile", "smoke", "--data", str(smoke), "--reference", str(ref), "--write"]
    )
    written = json.loads(ref.read_text())
    recorded = written["digests"]
    assert "expert/policy.zip" in recorded and "expert/training.parquet[bc 0]" in recorded
    assert written["machine"]["mkl_branch"] != "unknown" and written["machine"]["cpu"]
    assert any(k.startswith("ccwnet/") and k.endswith("model.pt") for k in recorded)
    reproduction.main(["--profile", "smoke", "--data", str(smoke), "--reference", str(ref)])
    assert f"{len(recorded)} of {len(recorded)} artifacts as recorded" in capsys.readouterr().out
    recorded["expert/training.parquet[bc 0]"] = "0" * 64  # another machine's first round
    recorded["labels.parquet"] = "0" * 64
    ref.write_text(json.dumps({"digests": recorded}))
    with pytest.raises(SystemExit) as done:
        reproduction.main(["--profile", "smoke", "--data", str(smoke), "--reference", str(ref)])
    out = capsys.readouterr().out
    assert done.value.code == 1
    assert "first to differ (stage order): expert/training.parquet[bc 0]; 2 differ" in out
    assert "the reference's machine: not recorded; this machine: " in out and "MKL's" in out
    # A content digest: wall-clock seconds aside, any other value counts.
    table = tmp_path / "t.parquet"
    frame = pd.DataFrame({"x": [1.0, 2.0], "seconds": [3.0, 4.0]})
    frame.to_parquet(table)
    before = reproduction.content_digest(table)
    frame.assign(seconds=[9.0, 9.0]).to_parquet(table)
    assert reproduction.content_digest(table) == before
    frame.assign(x=[1.0, 2.0 + 1e-12]).to_parquet(table)
    assert reproduction.content_digest(table) != before
    # An unreadable record is named as such, not taken for a stage never made.
    data = tmp_path / "smoke"
    shutil.copytree(smoke, data)
    (data / "labels.json").write_text("{")
    ref.write_text(json.dumps({"digests": written["digests"]}))
    with pytest.raises(SystemExit):
        reproduction.main(["--profile", "smoke", "--data", str(data), "--reference", str(ref)])
    out = capsys.readouterr().out
    assert "2 not checked: the record of labels is unreadable: " in out, out
    assert "labels.json: not a complete provenance record (JSONDecodeError)" in out
    assert "not made here" not in out


def test_the_recorded_smoke_digests_name_every_artifact_of_the_smoke_chain(smoke):
    """The repository's reference lists what the chain makes (whether this machine's bytes equal
    it is `make check-reproduction`'s answer, printed, not a pass or fail of the suite)."""
    from pipeline.reporting.reproduction import ROOT as REPO
    from pipeline.reporting.reproduction import digests

    recorded = json.loads((REPO / "reproduction" / "smoke.json").read_text())["digests"]
    mine = digests(smoke)
    assert set(recorded) == set(mine)
    same = sum(mine[k] == recorded[k] for k in recorded)
    print(
        f"smoke chain: {same} of {len(recorded)} artifacts as recorded in reproduction/smoke.json"
    )


def test_remake_hints_paste_into_a_shell_and_name_make_only_in_the_checkout(
    tmp_path, monkeypatch, in_process
):
    from pipeline.infra.cli import remake_command

    smoke = get_profile("smoke")
    monkeypatch.chdir(ROOT)
    assert remake_command("labels", smoke, Path("data/smoke")) == "make labels PROFILE=smoke"
    spaced = tmp_path / "my data; rm x"
    hint = remake_command("labels", smoke, spaced)
    assert hint == f"python -m pipeline.stages labels --profile smoke --data '{spaced}'"
    assert shlex.split(hint)[-1] == str(spaced)
    monkeypatch.chdir(tmp_path)  # outside the checkout: no Makefile here
    assert remake_command("labels", smoke, Path("data/smoke")) == (
        "python -m pipeline.stages labels --profile smoke --data data/smoke"
    )
    # Messages name the program as it is run, not `__main__.py`.
    done = in_process("labels", "--profile", "smoke", "--bogus", cwd=tmp_path)
    assert done.returncode == 2 and "pipeline.stages labels: error: unrecognized" in done.stderr
