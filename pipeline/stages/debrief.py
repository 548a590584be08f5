"""Stage `debrief`: an explained flight as a Tacview replay and a pilot's debrief, with what-ifs (make debrief).

`make debrief RUN=<head>-<regime>-s<seed> FLIGHT=<seed> WHATIF="Lag@40:10,Dive@70:5"`
(defaults in `DebriefConfig`: the causal CBM seed-0 run and the report's track flight) writes
data/<profile>/debrief/<run>/<flight>/:

- `flight.acmi`: Tacview ACMI 2.2, the lead and the chase from JSBSim's own geodetic position
  and attitude, the chase carrying per step the concept scores, the active concepts, Da_j and
  IE_j and the in-cone flag; messages where the active concepts change or the chase leaves or
  re-enters the cone, a bookmark at each violation; each what-if's chase as an extra object;
- `debrief.md`: the flight told at each concept change and each violation, with `flight.png`;
- with what-ifs: `whatif.parquet` (eval/flights.parquet's columns per what-if flight),
  `whatif.png` (both flights' tracks, range and aspect) and a table of what changed.

The flight is flown again with the run's wrapper (it must land on eval/flights.parquet's
positions: the same code and settings) for the geodetic positions; its explanations are
eval/flights.parquet's own.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pandas as pd

from aircraft.teacher import Teacher
from aircraft.trail_env import ACTION_NAMES, TrailEnv
from ccwnet import final_references
from pipeline import figures
from pipeline.acmi import Event, Recording
from pipeline.artifacts import read_table, staged_folder, write_table
from pipeline.backbone import Backbone
from pipeline.cli import StageError, parse_stage_args, run_stage
from pipeline.concepts import SPEC, TREATMENT_COLUMNS, joint_name
from pipeline.config import LabelConfig, Profile, read_profile
from pipeline.explained import explain_frame, flight_frame, track_flight
from pipeline.flights import Flight, Sortie, fly
from pipeline.provenance import check_upstream
from pipeline.run_tables import FLIGHTS_SCHEMA, POSITION_COLUMNS, RUNS_SCHEMA, WHATIF_SCHEMA
from pipeline.splits import load_split
from pipeline.tables import RunKey
from pipeline.whatif import InterveningPilot, WhatIf, parse_whatifs
from pipeline.wrapped import WrappedPolicy, load_run

__all__ = ["main", "narrate", "stick_words"]

_LEAD_ID, _CHASE_ID, _WHATIF_ID = "101", "102", 0x201
_POSITION_TOLERANCE_FT = 1e-6


# ------------------------------------------------------------------ words
def stick_words(da: np.ndarray, floor: float = 1e-3) -> str:
    """What a local effect (pitch, roll) asks of the stick, in a pilot's words."""
    words = []
    order = np.argsort(-np.abs(da))
    for k in order:
        if abs(da[k]) < max(floor, 0.25 * float(np.abs(da).max())):
            continue
        if ACTION_NAMES[k] == "pitch":
            words.append("pull harder" if da[k] > 0 else "ease off the pull")
        else:
            words.append("roll right" if da[k] > 0 else "roll left")
    return ", ".join(words)


def _agreement(cos: float) -> str:
    if math.isnan(cos):
        return "no interventional estimate"
    word = "agrees" if cos >= 0.5 else "partly agrees" if cos > 0.0 else "disagrees"
    return f"the data's interventional effect {word} (cos {cos:+.2f})"


def active_names(row: pd.Series) -> list[str]:
    """The concepts the geometry labels active at a step, pair by pair."""
    return [SPEC.names[2 * p + (0 if row[c] else 1)] for p, c in enumerate(TREATMENT_COLUMNS)]


def _concept_line(row: pd.Series, name: str) -> str:
    pair = SPEC.pair_names[SPEC.names.index(name) // 2]
    score = row[f"score_{pair}"]
    believes = pair.split("_")[0 if score > 0 else 1]
    da = np.array([row[f"da_{name}_{a}"] for a in ACTION_NAMES])
    held = "holds it too" if believes == name else f"reads {believes}"
    words = stick_words(da)
    does = f"pushes the stick to {words}" if words else "barely moves the stick"
    return (f"**{name}** (the wrapper {held}, score {score:+.1f}): {does} (Δâ pitch "
            f"{da[0]:+.3f}, roll {da[1]:+.3f}); {_agreement(row[f'cos_{name}'])}")  # fmt: skip


def _joints(steps: pd.DataFrame) -> list[str]:
    """Each step's joint concept label, e.g. Lag-Dive."""
    return [joint_name(bool(a), bool(b)) for a, b in
            zip(steps["concept_lead"], steps["concept_climb"], strict=True)]  # fmt: skip


def moments(steps: pd.DataFrame) -> list[tuple[int, str]]:
    """(row index, what happened) at each change of the active concepts and each exit from or
    return to the cone, in time order; the first step opens the flight."""
    joint = _joints(steps)
    cone = steps["in_cone"].to_numpy()
    out = [(0, f"Start: {joint[0]}, {'inside' if cone[0] else 'outside'} the cone")]
    for i in range(1, len(steps)):
        if joint[i] != joint[i - 1]:
            out.append((i, f"{joint[i - 1]} → {joint[i]}"))
        if cone[i] != cone[i - 1]:
            out.append((i, "back inside the cone" if cone[i] else "cone violation: leaves the cone"))
    return out


def narrate(steps: pd.DataFrame) -> list[str]:
    """The flight in a pilot's words, one Markdown item per moment (see `moments`)."""
    lines, last = [], -1
    for i, what in moments(steps):
        row = steps.iloc[i]
        head = f"- **t = {row['t_s']:.1f} s**, {what}: range {row['range_ft']:.0f} ft, aspect " \
               f"{row['aspect_deg']:.1f}°"
        lines.append(head + ".")
        if i != last:  # a second moment at the same step: its concepts are already told
            lines += [f"  - {_concept_line(row, n)}" for n in active_names(row)]
        last = i
    return lines


# ------------------------------------------------------------------ replay
def _recording(cfg_time: str, flight: Flight, steps: pd.DataFrame, run: str,
               whatifs: list[tuple[WhatIf, Flight]], hz: int) -> Recording:  # fmt: skip
    """The flight, its what-ifs' chases (from their start) and the moments as ACMI."""
    tr = flight.trace
    lon0, lat0 = (float(v) for v in tr["lead_geodetic"][0, :2])
    rec = Recording(cfg_time, round(lon0, 2), round(lat0, 2),
                    f"Extended trail: {run}, held-out flight {flight.summary['seed']}")  # fmt: skip
    plane = {"Name": "F-16C", "Type": "Air+FixedWing"}
    rec.add_object(_LEAD_ID, **plane, Color="Blue", CallSign="Lead")
    rec.add_object(_CHASE_ID, **plane, Color="Green", CallSign=f"Chase ({run})")
    ids = {}
    for k, (w, _) in enumerate(whatifs):
        ids[w.label] = f"{_WHATIF_ID + k:x}"
        rec.add_object(ids[w.label], **plane, Color="Orange", CallSign=f"What-if {w.label}")
    said: dict[int, list[str]] = {}
    for i, what in moments(steps):
        said.setdefault(i, []).append(what)
    joint = _joints(steps)
    for i in range(len(steps)):
        row = steps.iloc[i]
        props = {"InCone": bool(row["in_cone"]), "Active": joint[i],
                 **{f"Score_{p}": row[f"score_{p}"] for p in SPEC.pair_names},
                 **{f"{kind}_{n}_{a}": row[f"{col}_{n}_{a}"] for kind, col in (("Da", "da"),
                    ("IE", "ie")) for n in SPEC.names for a in ACTION_NAMES}}  # fmt: skip
        poses = {_LEAD_ID: tr["lead_geodetic"][i], _CHASE_ID: tr["chase_geodetic"][i]}
        events = []
        where = f"range {row['range_ft']:.0f} ft, aspect {row['aspect_deg']:.1f}°"
        for what in said.get(i, []) if i > 0 else []:
            events.append(Event("Message", f"{what} ({where})", _CHASE_ID))
        if i > 0 and not row["in_cone"] and steps["in_cone"].iloc[i - 1]:
            events.append(Event("Bookmark", f"Cone violation at {row['t_s']:.1f} s ({where})"))
        for w, f in whatifs:
            k0 = round(w.start_s * hz)
            if k0 <= i < len(f.trace["t_s"]):
                poses[ids[w.label]] = f.trace["chase_geodetic"][i]
            if i == k0:
                events.append(Event("Message", f"What-if {w.label} starts", ids[w.label]))
        rec.frame(float(row["t_s"]), poses, {_CHASE_ID: props}, events)
    return rec


# ------------------------------------------------------------------ what-ifs
def _whatif_frame(flight: Flight, whatif: WhatIf, policy: WrappedPolicy, references,
                  rules: LabelConfig, key: RunKey) -> pd.DataFrame:  # fmt: skip
    frame = explain_frame(policy.model, policy.config, flight_frame(flight, rules),
                          flight.trace["z"], references)  # fmt: skip
    return frame.assign(**key._asdict(), whatif=whatif.label)[WHATIF_SCHEMA.names]


def _changes(factual: pd.DataFrame, whatif: WhatIf, f: pd.DataFrame, swapped: tuple[int, int],
             hz: int) -> list[str]:  # fmt: skip
    k0, k1 = round(whatif.start_s * hz), min(round(whatif.end_s * hz), len(factual) - 1, len(f) - 1)
    win = slice(k0, k1)

    def cells(g: pd.DataFrame) -> list[str]:
        return [f"{g['in_cone'].mean():.3f}", f"{g['in_cone'].iloc[win].mean():.3f}",
                f"{g['range_ft'].iloc[k1]:.0f}", f"{g['aspect_deg'].iloc[k1]:.1f}",
                f"{-(g['chase_pos_d'].iloc[k1] - g['chase_pos_d'].iloc[k0]):+.0f}"]  # fmt: skip

    note = f"{swapped[0]} steps swapped, {swapped[1]} of them already {whatif.concept}"
    if swapped[1] == swapped[0]:
        note += ": the flight flew it anyway, so the swap only redraws it"
    return [f"| {whatif.label} | as flown | " + " | ".join(cells(factual)) + " | |",
            f"| {whatif.label} | what-if | " + " | ".join(cells(f)) + f" | {note} |"]


# ------------------------------------------------------------------ stage
def _resolve_run(flights: pd.DataFrame, runs: pd.DataFrame, name: str) -> tuple[RunKey, str]:
    explained = flights[["head", "regime", "seed"]].drop_duplicates()
    keys = {RunKey(r.head, r.regime, int(r.seed)).name: RunKey(r.head, r.regime, int(r.seed))
            for r in explained.itertuples()}  # fmt: skip
    if name not in keys:
        raise StageError(f"no explained run {name!r}; the explained runs are {', '.join(keys)}")
    key = keys[name]
    path = runs.loc[(runs["head"] == key.head) & (runs["regime"] == key.regime)
                    & (runs["seed"] == key.seed), "path"]  # fmt: skip
    return key, str(path.iloc[0])


def _resolve_flight(mine: pd.DataFrame, flights: pd.DataFrame, requested: int, report_rule: int) -> int:
    seeds = sorted(int(s) for s in mine["flight_seed"].unique())
    seed = requested if requested >= 0 else track_flight(flights, report_rule)
    if seed not in seeds:
        raise StageError(f"no explained flight {seed}; the flights are {', '.join(map(str, seeds))}")
    return seed


def run(
    profile: Profile, data: Path, run_name: str, flight_seed: int, whatif_text: str | tuple[str, ...]
) -> Path:
    """Debrief one explained flight of one run, with its what-ifs; returns its folder."""
    check_upstream(profile, data, "report")  # the debrief reads what the report reads
    runs = read_table(data / "ccwnet" / "runs.parquet", RUNS_SCHEMA)
    flights = read_table(data / "eval" / "flights.parquet", FLIGHTS_SCHEMA)
    flown = read_profile(data / "eval" / "config.json", "evaluate")
    key, path = _resolve_run(flights, runs, run_name)
    mine = flights[(flights["head"] == key.head) & (flights["regime"] == key.regime)
                   & (flights["seed"] == key.seed)]  # fmt: skip
    seed = _resolve_flight(mine, flights, flight_seed, profile.report.track_flight)
    steps = mine[mine["flight_seed"] == seed].sort_values("step").reset_index(drop=True)
    try:
        whatifs = [w.clipped(flown.env.episode_s) for w in parse_whatifs(whatif_text)]
        clipped = [f"{asked.label} (to {w.label})" for w, asked in
                   zip(whatifs, parse_whatifs(whatif_text), strict=True) if w != asked]  # fmt: skip
    except ValueError as err:
        raise StageError(str(err)) from None

    backbone = Backbone.load(data / "expert" / "policy.zip", flown.expert,
                             flown.rollouts.latent_layers)
    policy = WrappedPolicy(backbone, *load_run(data, key, path, backbone))
    env, coach = TrailEnv(flown.env), Teacher(flown.env)
    flight = fly(env, coach, Sortie(seed=seed, backbone=policy))
    again = flight_frame(flight, flown.labels)
    if len(again) != len(steps) or not np.allclose(again[list(POSITION_COLUMNS)],
                                                    steps[list(POSITION_COLUMNS)], rtol=0,
                                                    atol=_POSITION_TOLERANCE_FT):  # fmt: skip
        raise StageError(f"{data / 'eval' / 'flights.parquet'}: flight {seed} of {key.name} "
                         f"flies differently now (other code or settings); remake it: make "
                         f"evaluate PROFILE={profile.name}")  # fmt: skip

    flown_whatifs, frames, table = [], {}, []
    if whatifs:
        references = final_references(policy.model, policy.config, load_split(data)["train"])
        for w in whatifs:
            pilot = InterveningPilot(policy, references, w, flown.labels.lead_rule,
                                     policy.config.samples, w.seed(seed))  # fmt: skip
            cf = fly(env, coach, Sortie(seed=seed, backbone=pilot))
            flown_whatifs.append((w, cf))
            frames[w.label] = _whatif_frame(cf, w, policy, references, flown.labels, key)
            table += _changes(steps, w, frames[w.label], (pilot.swapped, pilot.already),
                              flown.env.agent_hz)  # fmt: skip

    folder = data / "debrief" / key.name / str(seed)
    with staged_folder(folder) as out:
        _recording(profile.debrief.reference_time, flight, steps, key.name, flown_whatifs,
                   flown.env.agent_hz).write(out / "flight.acmi")  # fmt: skip
        panel = {f"{key.name}, flight {seed}": steps}
        figures.save(figures.track(panel, f"Held-out flight {seed}"), out / "track.png")
        figures.save(figures.timeline(panel, flown.env.cone, list(SPEC.names)), out / "timeline.png")
        if frames:
            write_table(pd.concat(frames.values(), ignore_index=True), out / "whatif.parquet",
                        WHATIF_SCHEMA)  # fmt: skip
            windows = {w.label: (w.start_s, w.end_s) for w in whatifs}
            figures.save(figures.whatif(steps, frames, windows, flown.env.cone), out / "whatif.png")
        text = _markdown(key, seed, steps, flight, table, clipped)
        (out / "debrief.md").write_text(text)
    print(f"debrief: {folder}/ (flight.acmi, debrief.md{', whatif.parquet' if frames else ''})")
    for label in clipped:
        print(f"debrief: what-if {label}: clipped at the flight's end")
    return folder


def _markdown(key: RunKey, seed: int, steps: pd.DataFrame, flight: Flight, table: list[str],
              clipped: list[str]) -> str:  # fmt: skip
    s = flight.summary
    parts = [
        f"# Debrief: {key.name}, held-out flight {seed}",
        "",
        f"{s['steps']} steps, in the cone {s['in_cone']:.1%} of the flight, "
        f"{s['time_outside_s']:.1f} s outside; ended by `{s['termination']}`. The replay is "
        f"`flight.acmi` (Tacview). Active concepts are the geometry's labels; the wrapper's "
        f"score is > 0 for a pair's first concept. Δâ is what the concept does to the stick "
        f"(pitch > 0 pulls, roll > 0 rolls right); the interventional effect is what the data "
        f"say it does.",
        "",
        "![track](track.png)",
        "",
        "![timeline](timeline.png)",
        "",
        "## The flight",
        "",
        *narrate(steps),
        "",
    ]
    if table:
        parts += [
            "## What if",
            "",
            "Each what-if flies the same seed from the same state; inside its window the pair's "
            "concept vectors are swapped for matched donors' of the named concept (rematched "
            "every step). Range, aspect and the height change (over the window) are read at "
            "the window's end.",
            "",
            "| what-if | flight | in-cone, whole flight | in-cone, window | range at end, ft | "
            "aspect at end, deg | height change, ft | |",
            "|---|---|---|---|---|---|---|---|",
            *table,
            "",
            *(f"The what-if {c} ran past the flight's end and was clipped to it.\n" for c in clipped),
            "![whatif](whatif.png)",
            "",
        ]
    return "\n".join(parts)


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", default=None, help="<head>-<regime>-s<seed> (an explained run)")
    parser.add_argument("--flight", type=int, default=None, help="held-out flight seed")
    parser.add_argument("--whatif", default=None,
                        help="comma-separated Concept@start_s:duration_s, e.g. Lag@40:10")  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    profile, data, args = parse_stage_args(__doc__.splitlines()[0], argv, _arguments)
    cfg = profile.debrief
    name = args.run if args.run is not None else cfg.run
    flight = args.flight if args.flight is not None else cfg.flight
    whatif = args.whatif if args.whatif is not None else cfg.whatif
    run_stage("debrief", lambda: run(profile, data, name, flight, whatif), profile, data,
              writes=False)  # fmt: skip


if __name__ == "__main__":
    main()
