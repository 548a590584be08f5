"""Every table the stages hand to each other: its schema, its reader and its row builders.

In the order of data/README.md, which documents each column. Schemas know the Make target that
writes their table, so that a bad or missing file names the command that remakes it.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from aircraft.hand_plans import HAND_PLANS
from aircraft.trail_env import (
    ACTION_NAMES,
    EPISODE_ENDS,
    OBSERVATION_NAMES,
    SAFETY_NAMES,
    STATE_NAMES,
)
from ccwnet import DIAGNOSTICS, HEADS
from pipeline.artifacts import ArtifactError, Column, Schema, read_table, reading
from pipeline.concepts import SPEC
from pipeline.config import REGIMES
from pipeline.flights import GENERATED, Flight
from pipeline.provenance import STAGES

__all__ = [
    "BALANCE_SCHEMA",
    "CLOSED_LOOP_SCHEMA",
    "EVAL_SCHEMA",
    "EXPERT_RUN",
    "FLIGHTS_SCHEMA",
    "FLIGHT_COLUMNS",
    "INTERVENTIONS_SCHEMA",
    "LABEL_SCHEMA",
    "METRICS_SCHEMA",
    "POSITION_COLUMNS",
    "RUNS_SCHEMA",
    "SPLITS",
    "SUMMARY_SCHEMA",
    "TIMING_SCHEMA",
    "TRAINING_SCHEMA",
    "WHATIF_SCHEMA",
    "RunKey",
    "episode_frame",
    "history_schema",
    "latent_width",
    "read_rollouts",
    "rollout_schema",
]

SPLITS = ("train", "val", "test")
"""The values of labels.parquet's `split`."""


class RunKey(NamedTuple):
    """One CCW-Net run (or the frozen expert, EXPERT_RUN): the key of every per-run table."""

    head: str
    regime: str
    seed: int

    @property
    def name(self) -> str:
        """The run's folder name under ccwnet/: <head>-<regime>-s<seed>."""
        return f"{self.head}-{self.regime}-s{self.seed}"


EXPERT_RUN = RunKey("expert", "expert", -1)
"""How per-run tables list the frozen expert."""

FLIGHT_COLUMNS = (
    Column("steps", "int64", "agent steps flown"),
    Column("in_cone", "float64", "in-cone fraction of the full flight (early end = outside)"),
    Column("time_outside_s", "float64", "seconds outside the cone (early end = outside)"),
    Column("worst_range_ft", "float64", "largest range excursion outside the band, ft"),
    Column("worst_aspect_deg", "float64", "largest aspect excursion outside the band, deg"),
    Column("safety_violations", "int64", "steps with a soft-limit violation"),
    Column("return", "float64", "episode return"),
    Column("termination", "string", "how the flight ended", values=EPISODE_ENDS),
)
"""The per-flight summary columns that every table of flights shares (see Flight.summary)."""

# ------------------------------------------------------------------ expert
TRAINING_SCHEMA = Schema(
    "expert/training",
    (
        Column(
            "phase",
            "string",
            "bc (coach-flown data), dagger (round k) or ppo",
            values=("bc", "dagger", "ppo"),
        ),
        Column("update", "int64", "round or PPO update index within the phase"),
        Column("timesteps", "int64", "env steps spent so far in the stage"),
        Column("in_cone", "float64", "in-cone fraction of the steps flown in this update"),
        Column("mean_return", "float64", "mean return of the episodes that ended", True),
        Column("episode_len", "float64", "mean length of the episodes that ended, steps", True),
        Column("terminations", "int64", "episodes ended by a hard limit (not the time limit)"),
        Column("safety_violations", "float64", "fraction of steps with a soft-limit violation"),
        Column("loss", "float64", "BC: imitation MSE; PPO: total loss of the update", True),
        Column("value_loss", "float64", "PPO value loss", True),
        Column("approx_kl", "float64", "PPO approximate KL of the update", True),
        *(
            Column(
                f"cost_{n}",
                "float64",
                f"PPO: mean {n} constraint cost per step of the "
                "rollout (the soft limit's positive part)",
                True,
            )
            for n in SAFETY_NAMES
        ),
        *(
            Column(
                f"multiplier_{n}",
                "float64",
                f"PPO: the {n} penalty weight the rollout was "
                "flown with (the Lagrange multiplier when lagrangian)",
                True,
            )
            for n in SAFETY_NAMES
        ),
        Column(
            "validation",
            "float64",
            "in-cone fraction on the validation seeds, where the "
            "checkpoint was validated (after the warm start, then every few PPO updates)",
            True,
        ),
        Column("seconds", "float64", "wall-clock seconds since the stage started"),
    ),
    target="expert",
)
EVAL_SCHEMA = Schema(
    "expert/eval",
    (
        Column(
            "policy",
            "string",
            "who flew: the planner, the reactive teacher or the expert",
            values=("planner", "teacher", "expert"),
        ),
        Column(
            "plan",
            "string",
            "the lead's plan: generated (from the seed) or a hand-written "
            "plan's name (aircraft.hand_plans)",
            values=(GENERATED, *HAND_PLANS),
        ),
        Column("seed", "int64", "held-out env seed"),
        *FLIGHT_COLUMNS,
        Column("fallbacks", "int64", "the planner's decisions that found no finite candidate "
               "and flew the reactive teacher's action (0 for other policies)"),
    ),
    target="expert",
    nonempty=True,
)


# ---------------------------------------------------------------- rollouts
def rollout_schema(latent_dim: int) -> Schema:
    """The columns of rollouts.parquet for an expert with the given latent width."""
    f32 = lambda name, doc: Column(name, "float32", doc)  # noqa: E731
    f64 = lambda name, doc: Column(name, "float64", doc)  # noqa: E731
    cols = [
        Column("episode", "int64", "episode index within the dataset"),
        Column("seed", "int64", "env seed of the episode"),
        Column("step", "int64", "agent step within the episode, from 0"),
        f64("t_s", "time since reset, s"),
        *(f32(f"x_{n}", f"observation {n} (see aircraft.trail_env)") for n in OBSERVATION_NAMES),
        *(f32(f"z_{i}", f"expert latent unit {i}") for i in range(latent_dim)),
        *(f32(f"y_{n}", f"expert action, {n} channel, [-1, 1]") for n in ACTION_NAMES),
        *(
            f32(f"a_{n}", f"flown action, {n} channel (y plus noise, clipped)")
            for n in ACTION_NAMES
        ),
        *(f64(f"lead_{n}", f"lead {n} (NED ft, ft/s, rad, g)") for n in STATE_NAMES),
        *(f64(f"chase_{n}", f"chase {n} (NED ft, ft/s, rad, g)") for n in STATE_NAMES),
        f64("range_ft", "range chase-lead, ft"),
        f64("aspect_deg", "aspect off the lead's tail, deg"),
        Column("in_cone", "bool", "inside the extended-trail cone"),
        *(f64(f"safety_{n}", f"soft-limit {n} (> 0 = violated)") for n in SAFETY_NAMES),
        f64("reward", "reward of the transition from this step"),
        Column("terminated", "bool", "the transition ended the episode at a hard limit"),
        Column("truncated", "bool", "the transition reached the time limit"),
        Column(
            "termination",
            "string",
            "how the episode ended, on its last row; '' before",
            values=("", *EPISODE_ENDS),
        ),
    ]
    return Schema("rollouts", tuple(cols), target="rollouts", nonempty=True)


def episode_frame(flight: Flight) -> pd.DataFrame:
    """One flight's trace as rollout rows."""
    tr, steps = flight.trace, flight.summary["steps"]
    cols: dict[str, np.ndarray] = {
        "episode": np.full(steps, flight.summary["episode"], np.int64),
        "seed": np.full(steps, flight.summary["seed"], np.int64),
        "step": np.arange(steps, dtype=np.int64),
        "t_s": tr["t_s"].astype(np.float64),
    }
    for block, names, key in (
        ("x", OBSERVATION_NAMES, "obs"), ("y", ACTION_NAMES, "y"), ("a", ACTION_NAMES, "flown"),
        ("lead", STATE_NAMES, "lead"), ("chase", STATE_NAMES, "chase"),
        ("safety", SAFETY_NAMES, "safety"),
    ):  # fmt: skip
        cols.update({f"{block}_{n}": tr[key][:, i] for i, n in enumerate(names)})
    cols.update({f"z_{i}": tr["z"][:, i] for i in range(tr["z"].shape[1])})
    cols.update(
        range_ft=tr["range_ft"], aspect_deg=tr["aspect_deg"], in_cone=tr["in_cone"].astype(bool),
        reward=tr["reward"].astype(np.float64), terminated=tr["terminated"].astype(bool),
        truncated=tr["truncated"].astype(bool),
    )  # fmt: skip
    ending = np.full(steps, "", dtype=object)
    ending[-1] = flight.summary["termination"]
    cols["termination"] = ending
    return pd.DataFrame(cols)


def latent_width(path: Path | str) -> int:
    """The number of latent columns z_* of rollouts.parquet (ArtifactError if none)."""
    with reading(path, "rollouts", "parquet file") as path:
        names = pq.read_schema(path).names
    width = sum(n.startswith("z_") for n in names)
    if width == 0:
        raise ArtifactError(path, "missing column 'z_0'", "rollouts")
    return width


def read_rollouts(path: Path | str, columns: list[str] | None = None) -> pd.DataFrame:
    """rollouts.parquet, checked against its schema (the latent width read from the file)."""
    return read_table(path, rollout_schema(latent_width(path)), columns)


# ------------------------------------------------------------------ labels
LABEL_SCHEMA = Schema(
    "labels",
    (
        Column("episode", "int64", "episode index (as in rollouts.parquet)"),
        Column("step", "int64", "agent step within the episode"),
        Column("pursuit_angle_deg", "float64", "signed pursuit angle off the line of sight, deg"),
        Column("flight_path_deg", "float64", "chase flight-path angle: > 0 Climb, else Dive"),
        Column("concept_lead", "bool", "True = Lead pursuit, False = Lag (see lead_rule)"),
        Column("concept_climb", "bool", "True = Climb, False = Dive"),
        Column("split", "string", "train, val or test", values=SPLITS),
    ),
    target="labels",
    nonempty=True,
)
BALANCE_SCHEMA = Schema(
    "label_balance",
    (
        Column("split", "string", "train, val or test", values=SPLITS),
        Column("concept_lead", "bool", "Lead (True) or Lag"),
        Column("concept_climb", "bool", "Climb (True) or Dive"),
        Column("rows", "int64", "rows of this joint label in the split"),
        Column("share", "float64", "share of the split's rows"),
    ),
    target="labels",
)

# ------------------------------------------------------------------ ccwnet
RUNS_SCHEMA = Schema(
    "ccwnet/runs",
    (
        Column("head", "string", "cbm, capsule or attention", values=HEADS),
        Column("regime", "string", "baseline or causal", values=REGIMES),
        Column("seed", "int64", "run seed"),
        Column("lambda_align", "float64", "alignment weight after warm-up"),
        Column("path", "string", "run folder, relative to the data folder"),
        Column("val_mse", "float64", "final validation MSE"),
        Column("val_alignment", "float64", "final validation mean active alignment"),
        Column("test_mse", "float64", "test imitation MSE"),
        *(Column(f"test_acc_{p}", "float64", f"test accuracy of the {p} pair")
          for p in SPEC.pair_names),
        Column("test_alignment", "float64", "test mean active cos(Da_j, IE_j), training references"),
        Column("test_phi_mu", "float64", "test mean interaction share"),
        Column("seconds", "float64", "training wall-clock seconds"),
    ),
    target="ccwnet",
    nonempty=True,
)  # fmt: skip


def history_schema() -> Schema:
    """Columns of each run's history.parquet (alignment columns are NaN during warm-up)."""
    f = lambda name, doc: Column(name, "float64", doc, nullable=True)  # noqa: E731
    cols = [
        Column("epoch", "int64", "epoch index"),
        Column("aligning", "bool", "alignment phase (after warm-up)"),
        Column("train_mse", "float64", "train imitation MSE"),
        f("train_align_loss", "mean masked alignment loss (NaN when not in the loss)"),
        Column("val_mse", "float64", "validation imitation MSE"),
        *(Column(f"val_acc_{p}", "float64", f"validation accuracy of pair {p}")
          for p in SPEC.pair_names),
        f("val_alignment", "validation mean active cos(Da_j, IE_j)"),
        *(f(f"val_cos_{n}", f"validation cos for concept {n} where active") for n in SPEC.names),
        f("val_phi_mu", "validation mean interaction share"),
        *(f(f"val_{d}", f"validation overlap diagnostic {d}") for d in DIAGNOSTICS),
        *(f(f"overlap_{d}", f"training-target overlap diagnostic {d}") for d in DIAGNOSTICS),
        f("train_phi_mu", "mean interaction share of the training targets"),
        Column("seconds", "float64", "wall-clock seconds of the epoch"),
    ]  # fmt: skip
    return Schema("ccwnet/history", tuple(cols), target="ccwnet")


# ---------------------------------------------------------------- evaluate
_RUN_KEYS = (
    Column(
        "head",
        "string",
        "cbm, capsule or attention ('expert' for the frozen expert)",
        values=(*HEADS, EXPERT_RUN.head),
    ),
    Column(
        "regime",
        "string",
        "baseline or causal ('expert' for the frozen expert)",
        values=(*REGIMES, EXPERT_RUN.regime),
    ),
    Column("seed", "int64", "run seed (-1 for the frozen expert)"),
)
METRICS_SCHEMA = Schema(
    "eval/metrics",
    (
        *_RUN_KEYS,
        Column("mse", "float64", "test imitation MSE"),
        *(Column(f"acc_{a}_{b}", "float64", f"test accuracy, {a}/{b}") for a, b in SPEC.pairs),
        Column("alignment", "float64", "test mean active cos(Da_j, IE_j)"),
        *(
            Column(f"cos_{n}", "float64", f"test cos for {n} where active", True)
            for n in SPEC.names
        ),
        Column("phi_mu", "float64", "test mean interaction share"),
        *(Column(d, "float64", f"overlap diagnostic {d}", True) for d in DIAGNOSTICS),
    ),
    target="evaluate",
    nonempty=True,
)
CLOSED_LOOP_SCHEMA = Schema(
    "eval/closed_loop",
    (
        *_RUN_KEYS,
        Column("flight_seed", "int64", "held-out env seed"),
        *FLIGHT_COLUMNS,
    ),
    target="evaluate",
    nonempty=True,
)
POSITION_COLUMNS = tuple(f"{who}_pos_{a}" for who in ("lead", "chase") for a in "ned")
FLIGHTS_SCHEMA = Schema(
    "eval/flights",
    (
        *_RUN_KEYS,
        Column("flight_seed", "int64", "held-out env seed"),
        Column("step", "int64", "agent step within the flight, from 0"),
        Column("t_s", "float64", "time since reset, s"),
        *(Column(c, "float64", f"{c.split('_')[0]} position, NED ft") for c in POSITION_COLUMNS),
        Column("range_ft", "float64", "range chase-lead, ft"),
        Column("aspect_deg", "float64", "aspect off the lead's tail, deg"),
        Column("in_cone", "bool", "inside the extended-trail cone (False = a cone violation)"),
        *(Column(f"a_{n}", "float32", f"action flown by the wrapper, {n}") for n in ACTION_NAMES),
        Column("pursuit_angle_deg", "float64", "pursuit angle (as in labels.parquet)"),
        Column("flight_path_deg", "float64", "chase flight-path angle (as in labels.parquet)"),
        Column("concept_lead", "bool", "geometric label: Lead (True) or Lag"),
        Column("concept_climb", "bool", "geometric label: Climb (True) or Dive"),
        *(Column(f"score_{p}", "float64", f"wrapper's score of {p}: > 0 = first")
          for p in SPEC.pair_names),
        *(Column(f"len_{n}", "float64", f"|c_{n}|, the concept vector's length") for n in SPEC.names),
        *(Column(f"da_{n}_{a}", "float64", f"local effect Da_{n} on {a}")
          for n in SPEC.names for a in ACTION_NAMES),
        *(Column(f"ie_{n}_{a}", "float64", f"interventional IE_{n} on {a} (0 if {n} inactive)")
          for n in SPEC.names for a in ACTION_NAMES),
        *(Column(f"cos_{n}", "float64", f"cos(Da_{n}, IE_{n}); NaN where {n} is inactive", True)
          for n in SPEC.names),
        Column("phi_mu", "float64", "interaction share of the step"),
    ),
    target="evaluate",
)  # fmt: skip

INTERVENTIONS_SCHEMA = Schema(
    "eval/interventions",
    (
        *_RUN_KEYS,
        Column("case", "int64", "the case's index: the same case for every run"),
        Column("flight_seed", "int64", "held-out env seed"),
        Column("step", "int64", "t0 as an agent step"),
        Column("t0_s", "float64", "t0, s since reset"),
        Column("pair", "string", "the concept pair swapped", values=SPEC.pair_names),
        Column("from_concept", "string", "the pair's concept at t0 in the factual flight",
               values=SPEC.names),
        Column("to_concept", "string", "the concept it is swapped to", values=SPEC.names),
        *(Column(f"dy_{a}", "float64", f"what-if minus factual action at t0, {a}")
          for a in ACTION_NAMES),
        *(Column(f"pred_ie_{a}", "float64", f"-IE of from_concept at t0, {a}: the data's "
                 f"prediction of dy") for a in ACTION_NAMES),
        *(Column(f"pred_da_{a}", "float64", f"-Da of from_concept at t0, {a}: the wrapper's "
                 f"explanation's prediction of dy") for a in ACTION_NAMES),
        Column("cos_ie", "float64", "cos(dy, -IE)"),
        Column("cos_da", "float64", "cos(dy, -Da): H5 at the action level"),
        Column("sign_ie", "float64", "share of action channels where sign(dy) = sign(-IE)"),
        Column("sign_da", "float64", "share of action channels where sign(dy) = sign(-Da)"),
        Column("d_range_ft", "float64", "what-if minus factual range at the window's end, ft; "
               "NaN if the what-if ended early", True),
        Column("d_alt_ft", "float64", "what-if minus factual altitude at the window's end, ft; "
               "NaN if the what-if ended early", True),
        Column("expected", "string", "what to_concept should do: range closes (Lead), range "
               "opens (Lag), ends higher (Climb), ends lower (Dive)"),
        Column("outcome_agrees", "float64", "1 if the flown outcome has the expected sign, else "
               "0; NaN if the what-if ended early: H5 at the outcome level", True),
        Column("swapped_steps", "int64", "steps of the window flown under the swap"),
        Column("already_steps", "int64", "of them, steps the geometry already labelled "
               "to_concept"),
    ),
    target="evaluate",
)  # fmt: skip

# ------------------------------------------------------------------ debrief
WHATIF_SCHEMA = Schema(
    "debrief/<run>/<flight>/whatif",
    (
        Column("whatif", "string", "the what-if, Concept@start_s:duration_s"),
        *FLIGHTS_SCHEMA.columns,
    ),
    target="debrief",
    nonempty=True,
)
"""The what-if flights of a debrief: eval/flights.parquet's columns, per what-if."""

# ------------------------------------------------------------------ report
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

# ----------------------------------------------------------------- timings
TIMING_SCHEMA = Schema(
    "timings/<stage>",
    (
        Column("stage", "string", "the stage (its Make target)", values=tuple(STAGES)),
        Column("seconds", "float64", "wall-clock seconds of the stage's last successful run"),
        Column("finished_utc", "string", "when it finished, ISO 8601 UTC"),
    ),
    target="all",
)
