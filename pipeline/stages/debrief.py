"""Stage `debrief`: an explained flight as a Tacview replay and a pilot's debrief, with what-ifs (make debrief).

`make debrief RUN=<head>-<regime>-s<seed> FLIGHT=<seed> WHATIF="Lag@40:10,Dive@70:5"`
(defaults in `DebriefConfig`: the causal CBM seed-0 run and the report's track flight) writes
data/<profile>/debrief/<run>/<flight>/<set>/, where <set> is `as-flown` or the what-ifs
(`whatif-Lag-40-10+Dive-70-5`), so that a request never replaces another's:

- `flight.acmi`: Tacview ACMI 2.2, the lead and the chase from JSBSim's own geodetic position
  and attitude, the chase carrying per step the concept scores, the active concepts, Da_j and
  IE_j and the in-cone flag; messages where the active concepts change or the chase leaves or
  re-enters the cone, a bookmark at each violation; each what-if's chase as an extra object;
- `debrief.md`: a summary (the lead's maneuvers, the time in the cone, each exit and its side,
  the end, the concept the wrapper leaned on and whether the data agree), then the events
  (flicker merged) with the chase's state and each concept's push in g and deg/s;
  `track.png` and `timeline.png`;
- with what-ifs: `whatif.parquet` (eval/flights.parquet's columns per what-if flight),
  `whatif.png` (both flights' tracks, range and aspect) and a table of what changed.

The flight is flown again with the run's wrapper (it must land on eval/flights.parquet's
positions: the same code and settings) for the geodetic positions and the chase's state; its
explanations are eval/flights.parquet's own.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from aircraft.teacher import Teacher
from aircraft.trail_env import TrailEnv
from ccwnet.explain import final_references
from fieldrules import check_value
from pipeline.concepts import SPEC
from pipeline.config import DebriefConfig, LabelConfig, Profile
from pipeline.flying.backbone import Backbone
from pipeline.flying.concept_truth import ExpertAnswers
from pipeline.flying.explained import explain_frame, flight_frame, track_flight
from pipeline.flying.flights import Flight, Sortie, episode_frame, fly
from pipeline.flying.whatif import InterveningPilot, WhatIf, parse_whatifs
from pipeline.flying.wrapped import WrappedPolicy, load_run
from pipeline.infra.artifacts import read_table, staged_folder, write_table
from pipeline.infra.cli import StageError, parse_stage_args, run_stage
from pipeline.infra.provenance import check_upstream, read_profile
from pipeline.reporting import figures
from pipeline.reporting.debrief import debrief_markdown, whatif_changes
from pipeline.reporting.pilot import chase_states, end_line
from pipeline.reporting.replay import recording
from pipeline.tables.ccwnet import RUNS_SCHEMA
from pipeline.tables.debrief import WHATIF_SCHEMA
from pipeline.tables.evaluate import FLIGHTS_SCHEMA, POSITION_COLUMNS
from pipeline.tables.shared import RunKey
from pipeline.tables.splits import load_split

__all__ = ["main", "run"]

_POSITION_TOLERANCE_FT = 1e-6


def whatif_set(labels: list[str]) -> str:
    """The folder of one debrief request under <run>/<flight>/: `as-flown`, or its what-ifs
    (Lag@40:10 and Dive@70:5: `whatif-Lag-40-10+Dive-70-5`), so that no request replaces
    another's."""
    if not labels:
        return "as-flown"
    return "whatif-" + "+".join(re.sub(r"[^A-Za-z0-9.]+", "-", x) for x in labels)


def _whatif_frame(
    flight: Flight,
    whatif: WhatIf,
    policy: WrappedPolicy,
    references,
    rules: LabelConfig,
    key: RunKey,
) -> pd.DataFrame:
    frame = explain_frame(
        policy.model, policy.config, flight_frame(flight, rules), flight.trace["z"], references
    )
    return frame.assign(**key._asdict(), whatif=whatif.label)[WHATIF_SCHEMA.names]


def _resolve_run(flights: pd.DataFrame, runs: pd.DataFrame, name: str) -> tuple[RunKey, str]:
    explained = flights[["head", "regime", "seed"]].drop_duplicates()
    keys = {
        RunKey(r.head, r.regime, int(r.seed)).name: RunKey(r.head, r.regime, int(r.seed))
        for r in explained.itertuples()
    }
    if name not in keys:
        raise StageError(f"no explained run {name!r}; the explained runs are {', '.join(keys)}")
    key = keys[name]
    path = runs.loc[
        (runs["head"] == key.head) & (runs["regime"] == key.regime) & (runs["seed"] == key.seed),
        "path",
    ]
    return key, str(path.iloc[0])


def _resolve_flight(
    mine: pd.DataFrame, flights: pd.DataFrame, requested: int, report_rule: int
) -> int:
    seeds = sorted(int(s) for s in mine["flight_seed"].unique())
    seed = requested if requested >= 0 else track_flight(flights, report_rule)
    if seed not in seeds:
        raise StageError(
            f"no explained flight {seed}; the flights are {', '.join(map(str, seeds))}"
        )
    return seed


def run(
    profile: Profile,
    data: Path,
    run_name: str,
    flight_seed: int,
    whatif_text: str | tuple[str, ...],
) -> Path:
    """Debrief one explained flight of one run, with its what-ifs; returns its folder."""
    check_upstream(profile, data, "report")  # the debrief reads what the report reads
    runs = read_table(data / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    flights = read_table(data / "eval" / "flights.parquet", FLIGHTS_SCHEMA)
    flown = read_profile(data / "eval" / "config.json", "evaluate")
    key, path = _resolve_run(flights, runs, run_name)
    mine = flights[
        (flights["head"] == key.head)
        & (flights["regime"] == key.regime)
        & (flights["seed"] == key.seed)
    ]
    seed = _resolve_flight(mine, flights, flight_seed, profile.report.track_flight)
    steps = mine[mine["flight_seed"] == seed].sort_values("step").reset_index(drop=True)
    try:
        asked = parse_whatifs(whatif_text)
        # A flight ends at its time limit or earlier (the chase lost the lead, left the cone):
        # a what-if is cut at the end of the flight as flown, not at episode_s.
        flight_s = len(steps) / flown.env.agent_hz
        whatifs = [w.clipped(flight_s) for w in asked]
        clipped = [
            f"{a.label} (to {w.label})" for w, a in zip(whatifs, asked, strict=True) if w != a
        ]
    except ValueError as err:
        raise StageError(str(err)) from None

    backbone = Backbone.load(
        data / "expert" / "policy.zip", flown.expert, flown.rollouts.latent_layers
    )
    policy = WrappedPolicy(backbone, *load_run(data, key, path, backbone))
    env, coach = TrailEnv(flown.env), Teacher(flown.env)
    flight = fly(env, coach, Sortie(seed=seed, backbone=policy))
    plan = env.plan  # the lead's maneuvers of this seed (a what-if flies the same)
    again = flight_frame(flight, flown.labels)
    if len(again) != len(steps) or not np.allclose(
        again[list(POSITION_COLUMNS)],
        steps[list(POSITION_COLUMNS)],
        rtol=0,
        atol=_POSITION_TOLERANCE_FT,
    ):
        raise StageError(
            f"{data / 'eval' / 'flights.parquet'}: flight {seed} of {key.name} "
            f"flies differently now (other code or settings); remake it: make "
            f"evaluate PROFILE={profile.name}"
        )

    flown_whatifs, frames, table = [], {}, []
    if whatifs:
        references = final_references(policy.model, policy.config, load_split(data)["train"])
        for w in whatifs:
            pilot = InterveningPilot(
                policy, references, w, flown.labels.lead_rule, policy.config.samples, w.seed(seed)
            )
            cf = fly(env, coach, Sortie(seed=seed, backbone=pilot))
            flown_whatifs.append((w, cf))
            frames[w.label] = _whatif_frame(cf, w, policy, references, flown.labels, key)
            table += whatif_changes(
                steps, w, frames[w.label], (pilot.swapped, pilot.already), flown.env.agent_hz
            )

    states = chase_states(flight.trace, steps, flown.env.agent_hz)
    end = end_line(flight.summary["termination"], steps, states, flown.env.episode_s)
    # named as asked, not as clipped
    folder = data / "debrief" / key.name / str(seed) / whatif_set([w.label for w in asked])
    with staged_folder(folder) as out:
        recording(
            profile.debrief.reference_time,
            flight,
            steps,
            key.name,
            flown_whatifs,
            flown.env.agent_hz,
        ).write(out / "flight.acmi")
        panel = {f"{key.name}, flight {seed}": steps}
        figures.save(figures.track(panel, f"Held-out flight {seed}"), out / "track.png")
        figures.save(
            figures.timeline(panel, flown.env.cone, list(SPEC.names)), out / "timeline.png"
        )
        if frames:
            write_table(
                pd.concat(frames.values(), ignore_index=True), out / "whatif.parquet", WHATIF_SCHEMA
            )
            windows = {w.label: (w.start_s, w.end_s) for w in whatifs}
            figures.save(figures.whatif(steps, frames, windows, flown.env.cone), out / "whatif.png")
        answers = ExpertAnswers(episode_frame(flight), flown, backbone)
        text = debrief_markdown(
            key,
            seed,
            steps,
            states,
            plan,
            flown.env,
            profile.debrief.hold_s,
            end,
            table,
            clipped,
            answers,
        )
        (out / "debrief.md").write_text(text)
    print(f"debrief: {folder}/ (flight.acmi, debrief.md{', whatif.parquet' if frames else ''})")
    for label in clipped:
        print(f"debrief: what-if {label}: clipped at the flight's end")
    return folder


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", default=None, help="<head>-<regime>-s<seed> (an explained run)")
    parser.add_argument(
        "--flight", default=None, help="held-out flight seed; -1: the report's track flight"
    )
    parser.add_argument(
        "--whatif", default=None, help="comma-separated Concept@start_s:duration_s, e.g. Lag@40:10"
    )


def _flight(text: str) -> int:
    """--flight (Make's FLIGHT) as a seed; one line and exit 2 when it is not one."""
    try:
        value = int(text.strip())
        check_value(DebriefConfig, "flight", value, "FLIGHT")
    except ValueError as err:
        if "must be" not in str(err):
            err = f"FLIGHT = {text!r}: must be a whole number, a held-out flight seed or -1"
        sys.exit(f"debrief: error: {err}")
    return value


def main(argv: list[str] | None = None) -> None:
    profile, data, args = parse_stage_args("debrief", __doc__.splitlines()[0], argv, _arguments)
    cfg = profile.debrief
    name = args.run if args.run is not None else cfg.run
    flight = _flight(args.flight) if args.flight is not None else cfg.flight
    whatif = args.whatif if args.whatif is not None else cfg.whatif
    run_stage(
        "debrief",
        lambda: run(profile, data, name, flight, whatif),
        profile,
        data,
        writes=False,
        locked=True,
    )


if __name__ == "__main__":
    main()
