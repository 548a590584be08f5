"""The debrief: Tacview replays read back by a parser written by others, what-if flights, the
pilot's words, and H5's cases scored on hand-built flights with known answers."""

import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import make
from pyacmi import Acmi

from aircraft.lead import Segment
from aircraft.trail_env import STATE_NAMES, TrailConfig
from pipeline.concepts import SPEC, joint_name
from pipeline.flying.flights import Flight
from pipeline.flying.interventions import Case, draw_cases, score_cases
from pipeline.flying.whatif import WhatIf, parse_whatifs
from pipeline.infra.artifacts import read_table
from pipeline.profiles import get_profile
from pipeline.reporting.acmi import Event, Recording, escape
from pipeline.reporting.debrief import debrief_markdown, label_events, moments
from pipeline.reporting.pilot import Stick, end_line
from pipeline.tables.debrief import WHATIF_SCHEMA
from pipeline.tables.evaluate import FLIGHTS_SCHEMA
from pipeline.tables.shared import RunKey

ROOT = Path(__file__).parents[1]
M_PER_DEG = 111_320.0  # metres per degree of latitude, near enough for a 1 m check at 37 N


# ------------------------------------------------------------------ ACMI
def _hand_recording() -> Recording:
    rec = Recording("2026-01-01T12:00:00Z", -117.0, 37.0, "two, ships")
    rec.add_object("101", Name="F-16C", Type="Air+FixedWing", CallSign="Lead")
    rec.add_object("1a2", Name="F-16C", Type="Air+FixedWing", CallSign="Chase, 2")
    for k in range(3):
        t = 0.1 * k
        rec.frame(
            t,
            {
                "101": np.array([-117.001 + 1e-5 * k, 37.002, 4500.0 + k, 10.0, 2.0, 90.0]),
                "1a2": np.array([-117.003, 37.001 - 1e-5 * k, 4400.0, -5.0, 1.0, 359.5]),
            },
            {"1a2": {"Score_Lead_Lag": 0.25 * k, "InCone": k != 1, "Active": "Lead-Dive"}},
            [Event("Message", "Lead, then Lag", "1a2")] if k == 1 else [],
        )
    return rec


def test_a_recording_reads_back_with_pyacmi(tmp_path):
    path = _hand_recording().write(tmp_path / "hand.acmi")
    acmi = Acmi()
    acmi.load_acmi(str(path))
    assert acmi.file_type == "text/acmi/tacview" and acmi.file_version == 2.2
    assert set(acmi.objects) == {"101", "1a2"} and acmi.timeframes == [0.0, 0.1, 0.2]
    lead, chase = acmi.objects["101"], acmi.objects["1a2"]
    assert lead.name == "F-16C" and chase.call_sign() == "Chase\\, 2"  # pyacmi keeps the escape
    # Longitude first, then latitude, both absolute once the reference is added; metres.
    assert lead.longitude(0.2) == pytest.approx(-117.001 + 2e-5, abs=1e-9)
    assert lead.latitude(0.2) == pytest.approx(37.002, abs=1e-9)
    assert lead.altitude(0.2) == pytest.approx(4502.0)
    assert (chase.roll(0.0), chase.pitch(0.0), chase.yaw(0.0)) == (-5.0, 1.0, 359.5)
    assert chase.get_value("Score_Lead_Lag", 0.2) == "0.5"
    assert chase.get_value("InCone", 0.1) == "0"


def test_text_is_escaped_and_frames_must_move_forward(tmp_path):
    assert escape("range 900 ft, aspect 40") == "range 900 ft\\, aspect 40"
    assert escape("two\nlines") == "two\\\nlines"
    assert Event("Bookmark", "out, again").line() == "0,Event=Bookmark|out\\, again"
    assert Event("Message", "hi", "102").line() == "0,Event=Message|102|hi"
    text = _hand_recording().text()
    assert text.splitlines()[:3] == [
        "FileType=text/acmi/tacview",
        "FileVersion=2.2",
        "0,ReferenceTime=2026-01-01T12:00:00Z",
    ]
    assert "0,Event=Message|1a2|Lead\\, then Lag" in text
    rec = _hand_recording()
    with pytest.raises(ValueError, match="must increase"):
        rec.frame(0.2, {})
    with pytest.raises(ValueError):
        rec.add_object("xyz")  # ids are hexadecimal


# ------------------------------------------------------------------ words
def test_what_ifs_parse_and_refuse_bad_input():
    w = WhatIf.parse("Lag@40:10")
    assert (w.concept, w.start_s, w.duration_s, w.end_s) == ("Lag", 40.0, 10.0, 50.0)
    assert (w.pair, w.first, w.label) == (0, False, "Lag@40:10")
    assert (WhatIf.parse("Climb@1.5:2").pair, WhatIf.parse("Climb@1.5:2").first) == (1, True)
    assert parse_whatifs("Lag@40:10, Dive@70:5") == (w, WhatIf("Dive", 70.0, 5.0))
    assert parse_whatifs("") == parse_whatifs("none") == ()
    with pytest.raises(
        ValueError, match="no concept 'Loop'; the concepts are Lead, Lag, Climb, Dive"
    ):
        WhatIf.parse("Loop@1:2")
    for bad in ("Lag", "Lag@40", "Lag@x:1", "Lag@-1:2", "Lag@3:0"):
        with pytest.raises(ValueError):
            WhatIf.parse(bad)
    for text, message in [
        ("Lead@5:inf", "what-if Lead@5:inf: the duration must be a finite time > 0 s"),
        ("Lead@nan:5", "the start must be a time >= 0 s"),
        ("Lag@40:10,,Dive@5:5", "an empty one between commas"),
        (",", "an empty one between commas"),
        ("Lag@40:10, Lag@40.0:10", "what-if Lag@40:10 is given twice"),
    ]:
        with pytest.raises(ValueError, match=re.escape(message)):
            parse_whatifs(text)
    assert WhatIf("Dive", 110, 20).clipped(120.0) == WhatIf("Dive", 110, 10)
    assert w.clipped(120.0) is w
    with pytest.raises(
        ValueError, match="starts at or after the flight's end: the flight is 120 s"
    ):
        WhatIf("Dive", 130, 5).clipped(120.0)
    assert w.seed(10000) == WhatIf.parse("Lag@40:10").seed(10000) != w.seed(10001)


def test_a_concepts_push_is_told_in_g_and_degrees_per_second():
    stick = Stick.of(TrailConfig())  # 0.4 g and 0.25 rad/s (14.3 deg/s) per unit, per step
    assert stick.push(np.array([0.5, -0.2])) == "pull 0.20 g, roll left 2.9°/s"
    assert stick.push(np.array([-0.1, 0.3])) == "ease off 0.04 g, roll right 4.3°/s"
    assert stick.push(np.array([0.0, -0.05])) == "roll left 0.72°/s"  # two figures kept
    assert stick.push(np.array([1e-5, -1e-5])) == ""
    assert stick.push(np.array([0.0108, 0.0])) == "pull 0.0043 g"  # small pushes keep two figures


def _steps(lead, climb, cone) -> pd.DataFrame:
    n = len(lead)
    frame = {
        "t_s": np.arange(n) / 10,
        "range_ft": np.full(n, 1000.0),
        "aspect_deg": np.full(n, 38.0),
        "concept_lead": np.array(lead, bool),
        "concept_climb": np.array(climb, bool),
        "labelled_lead": np.ones(n, bool),
        "labelled_climb": np.ones(n, bool),
        "in_cone": np.array(cone, bool),
        "score_Lead_Lag": np.full(n, 2.0),
        "score_Climb_Dive": np.full(n, -1.0),
    }
    for name in SPEC.names:
        frame[f"da_{name}_pitch"], frame[f"da_{name}_roll"] = np.full(n, 0.1), np.full(n, -0.2)
        frame[f"cos_{name}"] = np.full(n, 0.9)
    return pd.DataFrame(frame)


def test_the_replays_moments_are_every_label_change_and_cone_exit():
    steps = _steps([1, 1, 0, 0, 0, 1], [0, 0, 0, 1, 1, 1], [1, 1, 1, 0, 0, 1])
    said = moments(steps)
    assert [i for i, _ in said] == [0, 2, 3, 3, 5, 5]
    assert said[1][1] == f"{joint_name(True, False)} → {joint_name(False, False)}"
    assert said[3][1] == "cone violation: leaves the cone" and said[5][1] == "back inside the cone"


def _lost_lead_flight():
    """10 s at 10 Hz: Lead-Dive 3 s, Lead/Lag flicker every 0.2 s for 2 s, then Lag-Dive; in
    the cone until 7 s, then falling behind; ends by lost_lead 4,400 ft down, banked 130° left."""
    n = 100
    lead = [True] * 30 + [(k // 2) % 2 == 1 for k in range(20)] + [False] * 50
    steps = _steps(lead, [False] * n, [True] * 70 + [False] * 30)
    steps["range_ft"] = np.r_[np.full(70, 1000.0), np.linspace(1600.0, 6000.0, 30)]
    steps["labelled_climb"] = np.r_[np.ones(80, bool), np.zeros(20, bool)]  # level at the end
    steps.loc[steps.index >= 80, "cos_Dive"] = np.nan
    steps.loc[steps.index >= 80, "cos_Lag"] = np.nan
    steps["score_Climb_Dive"] = 0.01
    steps["da_Lead_pitch"], steps["da_Lead_roll"] = 0.5, -0.2
    steps["da_Dive_pitch"], steps["da_Dive_roll"] = 0.01, 0.0
    states = pd.DataFrame(
        {
            "bank_deg": np.linspace(0.0, -130.0, n),
            "pitch_deg": np.linspace(2.0, -36.0, n),
            "nz_g": np.full(n, 1.0),
            "alt_ft": np.linspace(15_000.0, 10_600.0, n),
            "speed_kt": np.full(n, 400.0),
            "closure_fps": np.zeros(n),
        }
    )
    plan = (Segment("straight", 5.0), Segment("turn", 20.0, bank_deg=45.0, direction="left"))
    return steps, states, plan


def test_the_debrief_tells_a_hand_built_flight_summary_first_flicker_merged_and_its_end():
    steps, states, plan = _lost_lead_flight()
    env = TrailConfig()
    end = end_line("lost_lead", steps, states, env.episode_s)
    assert end.startswith(
        "The flight ended at 9.9 s of its 120 s by `lost_lead`: the chase 130° "
        "left bank, 36° nose-down, 1.0 g, 400 kt, 4,400 ft below its start"
    )
    text = debrief_markdown(
        RunKey("cbm", "causal", 0), 10001, steps, states, plan, env, 1.0, end, [], []
    )
    summary, flight = text.split("## The flight")
    assert (
        "- **The lead** flew: 0 to 5 s: straight and level; 5 to 10 s: a left turn at 45° bank."
        in summary
    )
    assert (
        "held the cone 70.0% of the 10.0 s flown (7.0 s inside); it left it 1 time, 3.0 s outside"
        in summary
    )
    assert (
        "at 7.0 s and never came back: it fell behind (range 1,600 ft > 1,500), at worst it fell "
        "behind (range 6,000 ft > 1,500), while the lead flew a left turn at 45° bank"
    ) in summary
    assert "- **The end.** " + end in summary
    # Lead pushes 0.54 action units on 40 steps, Lag 0.22 on 60, Dive 0.01 on 100: Lead leads.
    assert (
        "The wrapper leaned most on **Lead** (active 40% of the steps): on average it asks 0.20 g "
        "of pitch and 2.9°/s of roll per step; the data agree (cos ≥ 0.5) on 100% of its 40 "
        "steps with an estimate (mean cos +0.90)."
    ) in summary
    # 20 flicker changes are one event at the held label's start, with the span they took.
    events = [x for x in flight.splitlines() if x.startswith("- **t = ")]
    assert [x for x in events if "→" in x] == [
        "- **t = 5.0 s**, Lead-Dive → Lag-Dive, after 10 brief changes through Lag-Dive, Lead-Dive "
        "from 3.0 to 5.0 s: 66° left bank, 1.0 g, range 1,000 ft, aspect 38°, range steady."
    ]
    assert any(
        x.startswith("- **t = 7.0 s**, leaves the cone: fell behind (range 1,600 ft > 1,500): ")
        for x in events
    )
    assert events[-1] == "- **t = 9.9 s**, the end: " + end
    lead = "**Lead** (the wrapper holds it too, score +2.0): asks pull 0.20 g, roll left 2.9°/s per step"
    assert lead in flight
    assert "(the wrapper is undecided between Climb and Dive, score +0.01)" in flight
    assert "no interventional estimate: Climb/Dive is unlabelled here" in flight


def test_flicker_away_and_back_is_one_event_and_held_changes_are_each_told():
    hz = 10
    labels = ["A"] * 50 + ["B", "A"] * 5 + ["A"] * 40 + ["C"] * 30
    said = label_events(labels, hz, hold_s=2.0)
    assert said == [
        (50, "A flickers: 9 brief changes through A, B from 5.0 to 5.9 s, then A again"),
        (100, "A → C"),
    ]
    assert label_events(["A"] * 30 + ["B", "C"] * 3, hz, 2.0) == [
        (30, "A flickers to the end: 6 brief changes through B, C from 3.0 to 3.6 s")
    ]
    assert label_events(["A"] * 10, hz, 2.0) == [] and label_events([], hz, 2.0) == []


# ------------------------------------------------------------------ H5
def test_cases_are_drawn_reproducibly_where_the_window_fits():
    a = draw_cases([1, 2, 3], 50, window_steps=30, max_steps=200, hz=10, seed=4)
    assert a == draw_cases([1, 2, 3], 50, window_steps=30, max_steps=200, hz=10, seed=4)
    assert {c.flight_seed for c in a} <= {1, 2, 3} and {c.pair for c in a} == {0, 1}
    assert all(c.step >= 10 and c.step + 30 < 200 for c in a) and [c.case for c in a] == list(
        range(50)
    )
    with pytest.raises(ValueError, match="leaves no room"):
        draw_cases([1], 5, window_steps=195, max_steps=200, hz=10, seed=0)


def _flight(range_ft, alt_ft, y) -> Flight:
    n = len(range_ft)
    chase = np.zeros((n, len(STATE_NAMES)))
    chase[:, STATE_NAMES.index("alt_ft")] = alt_ft
    return Flight(
        {},
        {
            "t_s": np.arange(n) / 10,
            "range_ft": np.asarray(range_ft, float),
            "chase": chase,
            "y": np.asarray(y, np.float32),
        },
    )


def test_a_case_is_scored_against_its_explanation_and_the_factual_outcome():
    # The factual flight: range 1000 ft and 15,000 ft throughout, action (0.1, 0) at t0 = step 2.
    factual = {7: _flight([1000.0] * 6, [15000.0] * 6, [[0.1, 0.0]] * 6)}
    explained = pd.DataFrame(
        {
            "flight_seed": 7,
            "step": np.arange(6),
            "concept_lead": True,
            "concept_climb": False,
            **{
                f"{k}_{n}_{a}": 0.0
                for k in ("da", "ie")
                for n in SPEC.names
                for a in ("pitch", "roll")
            },
        }
    )
    # At t0 the chase is Lead: leaving it, the explanation says, pulls less (-Da = (-0.2, 0)).
    explained.loc[2, ["da_Lead_pitch", "ie_Lead_pitch", "ie_Lead_roll"]] = [0.2, 0.3, -0.1]
    case = Case(0, 7, 2, 0)
    flown = {
        "case": 0,
        "y0": np.array([0.0, 0.05]),
        "range_end": 1040.0,
        "alt_end": 14990.0,
        "steps": 4,
        "swapped": 3,
        "already": 1,
    }  # the window: 3 steps, read at step 5
    row = score_cases(RunKey("cbm", "causal", 0), [case], [flown], factual, explained, 3).iloc[0]
    assert (row["from_concept"], row["to_concept"], row["expected"]) == (
        "Lead",
        "Lag",
        "range opens",
    )
    np.testing.assert_allclose([row["dy_pitch"], row["dy_roll"]], [-0.1, 0.05], atol=1e-7)
    assert row["cos_da"] == pytest.approx(0.1 / math.hypot(-0.1, 0.05), abs=1e-6)
    cos_ie = (0.03 + 0.005) / (math.hypot(0.1, 0.05) * math.hypot(0.3, 0.1))  # -IE = (-0.3, 0.1)
    assert row["cos_ie"] == pytest.approx(cos_ie, abs=1e-6)
    assert row["sign_ie"] == 1.0 and row["sign_da"] == 0.5  # -Da's roll is 0: no sign to agree
    assert row["d_range_ft"] == pytest.approx(40.0) and row["outcome_agrees"] == 1.0
    # The same swap to Climb from Dive ends 10 ft lower: it disagrees; an early end has no outcome.
    climb = score_cases(
        RunKey("cbm", "causal", 0), [Case(1, 7, 2, 1)], [flown], factual, explained, 3
    ).iloc[0]
    assert (climb["to_concept"], climb["d_alt_ft"], climb["outcome_agrees"]) == (
        "Climb",
        -10.0,
        0.0,
    )
    ended = score_cases(
        RunKey("cbm", "causal", 0), [case], [{**flown, "steps": 2}], factual, explained, 3
    ).iloc[0]
    assert math.isnan(ended["outcome_agrees"]) and math.isnan(ended["d_range_ft"])


# ------------------------------------------------------------------ the stage
@pytest.fixture(scope="module")
def debriefed(smoke, tmp_path_factory):
    """A debrief with two what-ifs, in a copy of the smoke data (the shared one stays as
    `make all` left it)."""
    data = tmp_path_factory.mktemp("debrief") / "smoke"
    shutil.copytree(smoke, data, ignore=shutil.ignore_patterns("debrief"))
    cmd = [
        sys.executable,
        "-m",
        "pipeline.stages",
        "debrief",
        "--profile",
        "smoke",
        "--data",
        str(data),
        "--whatif",
        "Lag@5:3,Dive@12:20",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    folders = sorted((data / "debrief").glob("*/*/*"))
    assert [f.name for f in folders] == ["whatif-Lag-5-3+Dive-12-20"]
    return folders[0], done.stdout


@pytest.mark.slow
def test_make_debrief_runs_the_stage_with_the_asked_run_flight_and_what_ifs(project):
    plan = make(
        project, "-n", "debrief", "RUN=cbm-causal-s0", "FLIGHT=10000", "WHATIF=Lag@5:3,Dive@12:20"
    ).stdout
    assert (
        "-m pipeline.stages debrief --profile smoke --data data/smoke --run 'cbm-causal-s0' "
        "--flight '10000' --whatif 'Lag@5:3,Dive@12:20'"
    ) in plan


@pytest.mark.slow
def test_the_replay_is_jsbsims_flight(debriefed):
    import torch  # noqa: F401 - the wrapped policy's own

    from aircraft.trail_env import TrailEnv
    from pipeline.flying.backbone import Backbone
    from pipeline.flying.wrapped import WrappedPolicy
    from pipeline.infra.provenance import read_profile

    folder, _ = debriefed
    smoke = folder.parents[3]
    run, seed = folder.parents[1].name, int(folder.parent.name)
    acmi = Acmi()
    acmi.load_acmi(str(folder / "flight.acmi"))
    flights = read_table(smoke / "eval" / "flights.parquet", FLIGHTS_SCHEMA)
    key = RunKey(*run.split("-")[:2], int(run.split("-s")[-1]))
    mine = flights[
        (flights["head"] == key.head)
        & (flights["regime"] == key.regime)
        & (flights["seed"] == key.seed)
        & (flights["flight_seed"] == seed)
    ]
    times = np.array(acmi.timeframes)
    assert len(times) == len(mine) and (np.diff(times) > 0).all()
    assert {"101", "102", "201", "202"} <= set(acmi.objects)
    # Fly it again here and read JSBSim's own properties at a few steps.
    profile = read_profile(smoke / "eval" / "config.json", "evaluate")
    backbone = Backbone.load(
        smoke / "expert" / "policy.zip", profile.expert, profile.rollouts.latent_layers
    )
    policy = WrappedPolicy.load(backbone, smoke / "ccwnet" / run / "model.pt")
    env = TrailEnv(profile.env)
    obs, _ = env.reset(seed=seed)
    check = {0, 7, len(mine) // 2, len(mine) - 1}
    for k in range(len(mine)):
        if k in check:
            for obj, f16 in (("101", env.lead), ("102", env.chase)):
                fdm, o, t = f16.fdm, acmi.objects[obj], times[k]
                lat = fdm["position/lat-geod-deg"]
                assert abs(o.latitude(t) - lat) * M_PER_DEG < 1.0
                assert (
                    abs(o.longitude(t) - fdm["position/long-gc-deg"])
                    * M_PER_DEG
                    * math.cos(math.radians(lat))
                    < 1.0
                )
                assert abs(o.altitude(t) - fdm["position/h-sl-meters"]) < 1.0
                assert o.roll(t) == pytest.approx(fdm["attitude/phi-deg"], abs=0.01)
                assert o.pitch(t) == pytest.approx(fdm["attitude/theta-deg"], abs=0.01)
                assert o.yaw(t) == pytest.approx(fdm["attitude/psi-deg"] % 360, abs=0.01)
        obs, _, terminated, truncated, _ = env.step(policy.head(policy.latent(obs[None]))[0])
        if terminated or truncated:
            break


@pytest.mark.slow
def test_events_sit_where_the_labels_change_and_the_cone_is_left(debriefed):
    folder, _ = debriefed
    smoke = folder.parents[3]
    run, seed = folder.parents[1].name, int(folder.parent.name)
    flights = read_table(smoke / "eval" / "flights.parquet", FLIGHTS_SCHEMA)
    mine = flights[
        (flights["head"] + "-" + flights["regime"] + "-s" + flights["seed"].astype(str) == run)
        & (flights["flight_seed"] == seed)
    ].sort_values("step")
    joint = (mine["concept_lead"].astype(str) + mine["concept_climb"].astype(str)).to_numpy()
    changes = np.flatnonzero(joint[1:] != joint[:-1]) + 1
    cone = mine["in_cone"].to_numpy()
    exits = np.flatnonzero(~cone[1:] & cone[:-1]) + 1
    t_s = mine["t_s"].to_numpy()
    now, said, marked = 0.0, [], []
    for line in (folder / "flight.acmi").read_text().splitlines():
        if line.startswith("#"):
            now = float(line[1:])
        elif line.startswith("0,Event=Message|102|") and "→" in line:
            said.append(now)
        elif line.startswith("0,Event=Bookmark|"):
            marked.append(now)
    np.testing.assert_allclose(said, t_s[changes], atol=1e-9)
    np.testing.assert_allclose(marked, t_s[exits], atol=1e-9)
    text = (folder / "debrief.md").read_text()
    held = label_events(list(joint), 10, get_profile("smoke").debrief.hold_s)
    assert text.count("→") == sum("→" in what for _, what in held) and "![track](track.png)" in text
    assert text.index("## Summary") < text.index("## The flight") < text.index("## What if")
    # Each concept's push beside the expert's own counterfactual at that step (or why none).
    pushes = [line for line in text.splitlines() if line.startswith("  - **")]
    assert pushes and all(
        "the expert's own counterfactual" in line or "no counterfactual of the expert's" in line
        for line in pushes
    ), pushes
    # Clipped at the end of the flight as flown (it may end before its time limit).
    clipped = WhatIf("Dive", 12, 20).clipped(len(mine) / 10).label
    assert "- **The end.** The flight " in text and f"Dive@12:20 (to {clipped})" in text


@pytest.mark.slow
def test_what_if_flights_are_the_factual_flight_until_their_window(debriefed):
    folder, out = debriefed
    smoke = folder.parents[3]
    run, seed = folder.parents[1].name, int(folder.parent.name)
    assert "clipped" in out
    whatifs = read_table(folder / "whatif.parquet", WHATIF_SCHEMA)
    flights = read_table(smoke / "eval" / "flights.parquet", FLIGHTS_SCHEMA)
    mine = flights[
        (flights["head"] + "-" + flights["regime"] + "-s" + flights["seed"].astype(str) == run)
        & (flights["flight_seed"] == seed)
    ].set_index("step")
    clipped = WhatIf("Dive", 12, 20).clipped(len(mine) / 10).label
    assert list(dict.fromkeys(whatifs["whatif"])) == ["Lag@5:3", clipped]
    cols = ["chase_pos_n", "chase_pos_e", "chase_pos_d", "a_pitch", "a_roll"]
    for label, g in whatifs.groupby("whatif"):
        start = round(WhatIf.parse(label).start_s * 10)
        g = g.set_index("step")
        before = g.index[g.index <= start]  # the state at t0 is the factual one too
        pd.testing.assert_frame_equal(g.loc[before, cols[:3]], mine.loc[before, cols[:3]])
        pd.testing.assert_frame_equal(g.loc[before[:-1], cols[3:]], mine.loc[before[:-1], cols[3:]])
        # Inside the window the swap flies other actions than the wrapper did (even where the
        # concept was already active, the donors' concept vectors are not the chase's own).
        window = g.index[(g.index >= start) & (g.index < start + 10) & g.index.isin(mine.index)]
        assert not np.allclose(g.loc[window, cols[3:]], mine.loc[window, cols[3:]])
    png = folder / "whatif.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("option", "value", "expected"),
    [
        ("RUN", "cbm-causal-s9", "no explained run 'cbm-causal-s9'; the explained runs are cbm-"),
        ("FLIGHT", "4", "no explained flight 4; the flights are 10000"),
        ("WHATIF", "Loop@1:2", "no concept 'Loop'; the concepts are Lead, Lag, Climb, Dive"),
        ("WHATIF", "Lag@50:2", "starts at or after the flight's end: the flight is "),
    ],
)
def test_bad_debrief_requests_are_one_line_errors(
    project, smoke, in_process, option, value, expected
):
    """Through the stage's command line in this process; the last case through Make as well,
    whose RUN=, FLIGHT= and WHATIF= become the stage's --run, --flight and --whatif."""
    done = in_process("debrief", "--profile", "smoke", f"--{option.lower()}", value, cwd=project)
    assert done.returncode == 1
    lines = [x for x in done.stderr.splitlines() if x.startswith("debrief: error: ")]
    assert len(lines) == 1 and expected in lines[0], done.stderr[-800:]
    if value == "Lag@50:2":
        done = make(project, "debrief", f"{option}={value}")
        assert done.returncode != 0
        lines = [x for x in done.stderr.splitlines() if x.startswith("debrief: error: ")]
        assert len(lines) == 1 and expected in lines[0], done.stderr[-800:]
        assert "Traceback" not in done.stderr


@pytest.mark.slow
def test_h5_cases_are_the_same_for_every_run_and_agree_with_the_explained_flights(smoke):
    from aircraft.teacher import Teacher
    from aircraft.trail_env import TrailEnv
    from ccwnet.explain import final_references
    from pipeline.flying.backbone import Backbone
    from pipeline.flying.flights import Sortie, fly
    from pipeline.flying.whatif import InterveningPilot
    from pipeline.flying.wrapped import WrappedPolicy
    from pipeline.infra.provenance import read_profile
    from pipeline.tables.evaluate import INTERVENTIONS_SCHEMA
    from pipeline.tables.splits import load_split

    cases = read_table(smoke / "eval" / "interventions.parquet", INTERVENTIONS_SCHEMA)
    flights = read_table(smoke / "eval" / "flights.parquet", FLIGHTS_SCHEMA)
    profile = read_profile(smoke / "eval" / "config.json", "evaluate")
    runs = cases.groupby(["head", "regime", "seed"])
    assert runs.ngroups == flights.groupby(["head", "regime", "seed"]).ngroups
    ev, hz = profile.evaluate, profile.env.agent_hz
    window = round(ev.intervention_window_s * hz)
    drawn = draw_cases(
        sorted(flights["flight_seed"].unique()),
        ev.interventions,
        window,
        profile.env.max_steps,
        hz,
        ev.intervention_seed,
    )
    for (head, regime, seed), g in runs:
        mine = flights[
            (flights["head"] == head) & (flights["regime"] == regime) & (flights["seed"] == seed)
        ]
        lasts = mine.groupby("flight_seed")["step"].max()
        # Every drawn case whose factual flight lasts through its window, and no other.
        expect = {
            (c.case, c.flight_seed, c.step, SPEC.pair_names[c.pair])
            for c in drawn
            if lasts[c.flight_seed] >= c.step + window
        }
        assert (
            set(g[["case", "flight_seed", "step", "pair"]].itertuples(index=False, name=None))
            == expect
        )
    at = flights.set_index(["head", "regime", "seed", "flight_seed", "step"])
    for row in cases.itertuples():
        step = at.loc[(row.head, row.regime, row.seed, row.flight_seed, row.step)]
        pair = SPEC.pair_names.index(row.pair)
        active = SPEC.names[2 * pair + (0 if step[("concept_lead", "concept_climb")[pair]] else 1)]
        assert row.from_concept == active and row.to_concept != active
        assert row.pred_da_pitch == -step[f"da_{active}_pitch"]
        assert row.pred_ie_roll == -step[f"ie_{active}_roll"]
    # One case flown again here, from reset rather than from the replayed prefix.
    row = cases.iloc[0]
    run = f"{row['head']}-{row['regime']}-s{row['seed']}"
    backbone = Backbone.load(
        smoke / "expert" / "policy.zip", profile.expert, profile.rollouts.latent_layers
    )
    policy = WrappedPolicy.load(backbone, smoke / "ccwnet" / run / "model.pt")
    references = final_references(policy.model, policy.config, load_split(smoke)["train"])
    whatif = WhatIf(row["to_concept"], row["step"] / hz, profile.evaluate.intervention_window_s)
    pilot = InterveningPilot(
        policy,
        references,
        whatif,
        profile.labels.lead_rule,
        policy.config.samples,
        whatif.seed(int(row["flight_seed"])),
    )
    env, coach = TrailEnv(profile.env), Teacher(profile.env)
    cf = fly(env, coach, Sortie(seed=int(row["flight_seed"]), backbone=pilot))
    factual = fly(env, coach, Sortie(seed=int(row["flight_seed"]), backbone=policy))
    k = int(row["step"])
    np.testing.assert_allclose(
        cf.trace["y"][k] - factual.trace["y"][k], [row["dy_pitch"], row["dy_roll"]], atol=1e-6
    )
    end = k + round(profile.evaluate.intervention_window_s * hz)
    assert cf.trace["range_ft"][end] - factual.trace["range_ft"][end] == pytest.approx(
        row["d_range_ft"], abs=1e-6
    )


@pytest.mark.parametrize(
    ("flight", "message"),
    [
        (
            "abc",
            "debrief: error: FLIGHT = 'abc': must be a whole number, a held-out flight seed or -1",
        ),
        ("-2", "debrief: error: FLIGHT = -2: must be a held-out flight seed, or -1"),
        ("2.5", "must be a whole number"),
    ],
)
def test_a_bad_flight_is_one_line_before_anything_runs(tmp_path, flight, message):
    from pipeline.stages import debrief

    with pytest.raises(SystemExit) as done:
        debrief.main(["--profile", "smoke", "--data", str(tmp_path / "none"), "--flight", flight])
    assert message in str(done.value.code) and "\n" not in str(done.value.code)
    assert not (tmp_path / "none").exists()


@pytest.mark.slow
def test_the_docs_smoke_example_runs_and_a_second_request_keeps_the_firsts_what_ifs(
    smoke, tmp_path
):
    import shlex

    from conftest import copy_project

    project = copy_project(tmp_path / "ccw")  # its own copy: the shared smoke data stay as made
    shutil.copytree(smoke, project / "data" / "smoke")
    line = next(
        x
        for x in (ROOT / "docs" / "debrief.md").read_text().splitlines()
        if x.startswith("make debrief PROFILE=smoke")
    )
    done = make(project, *shlex.split(line)[1:])
    assert done.returncode == 0, done.stderr[-2000:]
    flight = project / "data" / "smoke" / "debrief" / "cbm-causal-s0" / "10001"
    assert (flight / "whatif-Lag-5-3" / "whatif.parquet").is_file()
    again = make(project, "debrief", "FLIGHT=10001")  # the same flight, no what-ifs
    assert again.returncode == 0, again.stderr[-2000:]
    assert (flight / "as-flown" / "debrief.md").is_file()
    assert (flight / "whatif-Lag-5-3" / "whatif.parquet").is_file(), (
        "the first request's what-ifs stay"
    )
    listed = make(project, "list").stdout
    assert "cbm-causal-s0 flight 10001 (as-flown)" in listed and "(whatif-Lag-5-3)" in listed
