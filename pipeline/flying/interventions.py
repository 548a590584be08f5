"""H5: do the explanations predict what an intervention on a concept does in flight?

A case is (held-out flight, step t0, concept pair). For each explained run, the case's flight
is replayed to t0 (the factual flight's own actions, open loop: the env is deterministic) and
flown on for the window with the pair swapped to the concept it is not at t0 (a what-if,
`pipeline.flying.whatif`). Scored against the factual flight and its explanation at t0:

- action level: the change of the action at t0, dy = y_whatif - y_factual, against what the
  explanation says leaving the active concept j does: -IE_j (the data's effect) and -Da_j (the
  wrapper's own local effect): cosines, and per channel whether the signs agree;
- outcome level: whether the flown consequence at the window's end has the sign the concept
  means to a pilot: to Lead closes range against the factual flight, to Lag opens it, to Climb
  ends higher, to Dive lower.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from aircraft.teacher import Teacher
from aircraft.trail_env import ACTION_NAMES, TrailConfig, TrailEnv, state_index
from ccwnet import Dataset, load_model
from ccwnet.explain import final_references
from pipeline.concepts import SPEC, TREATMENT_COLUMNS
from pipeline.config import ExpertConfig
from pipeline.flying.backbone import Backbone
from pipeline.flying.flights import Flight, Sortie, fly
from pipeline.flying.whatif import InterveningPilot, WhatIf
from pipeline.flying.wrapped import WrappedPolicy
from pipeline.tables.shared import RunKey
from pipeline.tables.splits import load_split

__all__ = ["Case", "CaseJob", "case_kit", "draw_cases", "fly_cases", "score_cases", "targets_of"]

_ALT = int(state_index("alt_ft")[0])
_EPS = 1e-12
_EXPECTED = {
    "Lead": "range closes",
    "Lag": "range opens",
    "Climb": "ends higher",
    "Dive": "ends lower",
}
"""What swapping to each concept should do over the window, in a pilot's terms."""


class Case(NamedTuple):
    """One intervention to fly: the same for every run."""

    case: int
    flight_seed: int
    step: int
    """t0 as an agent step of the flight."""
    pair: int
    """The concept pair swapped (SPEC order)."""


def draw_cases(
    seeds: list[int], count: int, window_steps: int, max_steps: int, hz: int, seed: int
) -> list[Case]:
    """`count` cases over the flights `seeds`, t0 from 1 s in to where the window still fits."""
    if max_steps - window_steps - 1 <= hz:
        raise ValueError(
            f"an intervention window of {window_steps} steps leaves no room in a "
            f"flight of {max_steps} steps"
        )
    rng = np.random.default_rng(seed)
    flights = rng.choice(np.asarray(seeds), count)
    steps = rng.integers(hz, max_steps - window_steps - 1, count)
    pairs = rng.integers(0, SPEC.num_pairs, count)
    drawn = zip(flights, steps, pairs, strict=True)
    return [Case(i, int(f), int(s), int(p)) for i, (f, s, p) in enumerate(drawn)]


class CaseJob(NamedTuple):
    """One run's cases, as a worker flies them."""

    model: Path
    backbone: Path
    expert: ExpertConfig
    latent_layers: tuple[int, ...]
    """The expert's hidden layers the wrapper reads (RolloutConfig.latent_layers)."""
    lead_rule: str
    window_steps: int
    cases: list[Case]
    targets: list[bool]
    """Per case, whether the concept swapped to is its pair's first."""
    prefixes: dict[int, np.ndarray]
    """Flight seed -> the factual flight's flown actions."""


def case_kit(data: Path, env: TrailConfig) -> tuple[Dataset, TrailEnv, Teacher]:
    """What a worker builds once: the training rows (the references), one env, a coach."""
    return load_split(data)["train"], TrailEnv(env), Teacher(env)


def fly_cases(kit: tuple[Dataset, TrailEnv, Teacher], job: CaseJob) -> list[dict[str, Any]]:
    """Fly every case of one run: per case the what-if's action at t0 and its state at the
    window's end."""
    import torch

    torch.set_num_threads(1)
    train, env, coach = kit
    model, cfg = load_model(job.model)
    policy = WrappedPolicy(Backbone.load(job.backbone, job.expert, job.latent_layers), model, cfg)
    references = final_references(model, cfg, train)
    hz, out = env.config.agent_hz, []
    for case, first in zip(job.cases, job.targets, strict=True):
        concept = SPEC.names[2 * case.pair + (0 if first else 1)]
        whatif = WhatIf(concept, case.step / hz, job.window_steps / hz)
        pilot = InterveningPilot(
            policy, references, whatif, job.lead_rule, cfg.samples, whatif.seed(case.flight_seed)
        )
        sortie = Sortie(
            seed=case.flight_seed,
            backbone=pilot,
            prefix=job.prefixes[case.flight_seed][: case.step],
            until_s=(case.step + job.window_steps + 1) / hz,
        )
        flight = fly(env, coach, sortie)
        tr = flight.trace
        out.append(
            {
                "case": case.case,
                "y0": tr["y"][0],
                "range_end": float(tr["range_ft"][-1]),
                "alt_end": float(tr["chase"][-1, _ALT]),
                "steps": len(tr["t_s"]),
                "swapped": pilot.swapped,
                "already": pilot.already,
            }
        )
    return out


def targets_of(cases: list[Case], explained: pd.DataFrame) -> list[bool]:
    """Per case, the concept swapped to: the one of its pair not active at t0 in the factual
    flight (explained: that run's flights.parquet rows)."""
    at = explained.set_index(["flight_seed", "step"])
    return [not bool(at.at[(c.flight_seed, c.step), TREATMENT_COLUMNS[c.pair]]) for c in cases]


def _cos(u: np.ndarray, v: np.ndarray) -> float:
    return float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v) + _EPS))


def score_cases(
    key: RunKey,
    cases: list[Case],
    flown: list[dict[str, Any]],
    factual: dict[int, Flight],
    explained: pd.DataFrame,
    window_steps: int,
) -> pd.DataFrame:
    """eval/interventions.parquet rows of one run."""
    at = explained.set_index(["flight_seed", "step"])
    rows = []
    for case, cf in zip(cases, flown, strict=True):
        f = factual[case.flight_seed].trace
        row = at.loc[(case.flight_seed, case.step)]
        was_first = bool(row[TREATMENT_COLUMNS[case.pair]])
        source = SPEC.names[2 * case.pair + (0 if was_first else 1)]
        target = SPEC.names[2 * case.pair + (1 if was_first else 0)]
        dy = np.asarray(cf["y0"], np.float64) - f["y"][case.step].astype(np.float64)
        ie = -row[[f"ie_{source}_{a}" for a in ACTION_NAMES]].to_numpy(np.float64)
        da = -row[[f"da_{source}_{a}" for a in ACTION_NAMES]].to_numpy(np.float64)
        end = case.step + window_steps
        full = cf["steps"] == window_steps + 1
        d_range = cf["range_end"] - float(f["range_ft"][end]) if full else np.nan
        d_alt = cf["alt_end"] - float(f["chase"][end, _ALT]) if full else np.nan
        sign = {"Lead": -d_range, "Lag": d_range, "Climb": d_alt, "Dive": -d_alt}[target]
        rows.append(
            {
                **key._asdict(),
                "case": case.case,
                "flight_seed": case.flight_seed,
                "step": case.step,
                "t0_s": float(f["t_s"][case.step]),
                "pair": SPEC.pair_names[case.pair],
                "from_concept": source,
                "to_concept": target,
                **{f"dy_{a}": dy[k] for k, a in enumerate(ACTION_NAMES)},
                **{f"pred_ie_{a}": ie[k] for k, a in enumerate(ACTION_NAMES)},
                **{f"pred_da_{a}": da[k] for k, a in enumerate(ACTION_NAMES)},
                "cos_ie": _cos(dy, ie),
                "cos_da": _cos(dy, da),
                "sign_ie": float(np.mean(np.sign(dy) == np.sign(ie))),
                "sign_da": float(np.mean(np.sign(dy) == np.sign(da))),
                "d_range_ft": d_range,
                "d_alt_ft": d_alt,
                "expected": _EXPECTED[target],
                "outcome_agrees": float(sign > 0.0) if full else np.nan,
                "swapped_steps": cf["swapped"],
                "already_steps": cf["already"],
            }
        )
    return pd.DataFrame(rows)
