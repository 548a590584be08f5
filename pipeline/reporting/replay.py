"""An explained flight and its what-ifs as a Tacview recording (ACMI), with the debrief's moments
as messages.
"""

from __future__ import annotations

import pandas as pd

from aircraft.trail_env import ACTION_NAMES
from pipeline.concepts import SPEC
from pipeline.flying.flights import Flight
from pipeline.flying.whatif import WhatIf
from pipeline.reporting.acmi import Event, Recording
from pipeline.reporting.debrief import joint_names, moments

__all__ = ["recording"]

_LEAD_ID, _CHASE_ID, _WHATIF_ID = "101", "102", 0x201


def recording(
    cfg_time: str,
    flight: Flight,
    steps: pd.DataFrame,
    run: str,
    whatifs: list[tuple[WhatIf, Flight]],
    hz: int,
) -> Recording:
    """The flight, its what-ifs' chases (from their start) and the moments as ACMI."""
    tr = flight.trace
    lon0, lat0 = (float(v) for v in tr["lead_geodetic"][0, :2])
    rec = Recording(
        cfg_time,
        round(lon0, 2),
        round(lat0, 2),
        f"Extended trail: {run}, held-out flight {flight.summary['seed']}",
    )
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
    joint = joint_names(steps)
    for i in range(len(steps)):
        row = steps.iloc[i]
        props = {
            "InCone": bool(row["in_cone"]),
            "Active": joint[i],
            **{f"Score_{p}": row[f"score_{p}"] for p in SPEC.pair_names},
            **{
                f"{kind}_{n}_{a}": row[f"{col}_{n}_{a}"]
                for kind, col in (("Da", "da"), ("IE", "ie"))
                for n in SPEC.names
                for a in ACTION_NAMES
            },
        }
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
