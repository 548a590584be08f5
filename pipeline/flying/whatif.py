"""What-if flights: a wrapped policy that flies, for a while, as if one concept were active.

`WhatIf("Lag", 40, 10)` asks "what if the chase had flown Lag from t = 40 s for 10 s?". The
`InterveningPilot` answers it in closed loop: inside the window, at every step, the pair's
concept vectors are swapped for those of donors matched (on the step's observations) in the
treatment group where the pair is the named concept and the other pair is as the geometry
labels it: the swap the mediation estimator makes for IE_j (`ccwnet.mediation.intervene`), the action
flown being the mean over the run's `samples` donors. Donors are rematched at every step to
the state the chase is in, from one generator seeded per flight and what-if. Outside the
window it is the wrapped policy itself, so a what-if flight of the same seed is the factual
flight up to the window's start, to the bit.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ccwnet.mediation import intervene
from ccwnet.references import References
from pipeline.concepts import SPEC, treatment_of
from pipeline.flying.wrapped import WrappedPolicy

__all__ = ["InterveningPilot", "WhatIf", "parse_whatifs"]

_EPS_S = 1e-9


@dataclass(frozen=True)
class WhatIf:
    """Fly `concept` from `start_s` for `duration_s` seconds."""

    concept: str
    """The concept the swapped pair is made to be: one of SPEC.names."""
    start_s: float
    """Time since reset at which the intervention starts, s."""
    duration_s: float
    """How long it lasts, s."""

    def __post_init__(self) -> None:
        if self.concept not in SPEC.names:
            raise ValueError(
                f"no concept {self.concept!r}; the concepts are {', '.join(SPEC.names)}"
            )
        if not (np.isfinite(self.start_s) and self.start_s >= 0.0):
            raise ValueError(
                f"what-if {self.concept}@{self.start_s:g}: the start must be a time "
                f">= 0 s since the flight began"
            )
        if not (np.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise ValueError(
                f"what-if {self.concept}@{self.start_s:g}:{self.duration_s:g}: the "
                f"duration must be a finite time > 0 s"
            )

    @classmethod
    def parse(cls, text: str) -> WhatIf:
        """`Concept@start:duration`, times in seconds, e.g. `Lag@40:10`."""
        concept, at, times = text.strip().partition("@")
        start, colon, duration = times.partition(":")
        if not (at and colon):
            raise ValueError(
                f"what-if {text!r}: write it as Concept@start:duration, e.g. Lag@40:10"
            )
        try:
            return cls(concept.strip(), float(start), float(duration))
        except ValueError as err:
            if "could not convert" in str(err):
                raise ValueError(f"what-if {text!r}: start and duration must be seconds") from None
            raise

    @property
    def label(self) -> str:
        return f"{self.concept}@{self.start_s:g}:{self.duration_s:g}"

    @property
    def pair(self) -> int:
        """The index of the concept's pair."""
        return SPEC.names.index(self.concept) // 2

    @property
    def first(self) -> bool:
        """Whether the concept is its pair's first (the pair's treatment column is True)."""
        return SPEC.names.index(self.concept) % 2 == 0

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def clipped(self, flight_s: float) -> WhatIf:
        """The what-if cut to a flight of flight_s seconds (ValueError if it starts after)."""
        if self.start_s >= flight_s:
            raise ValueError(
                f"what-if {self.label} starts at or after the flight's end: the flight is "
                f"{flight_s:g} s long, so a what-if must start before {flight_s:g} s"
            )
        if self.end_s <= flight_s:
            return self
        return WhatIf(self.concept, self.start_s, flight_s - self.start_s)

    def seed(self, flight_seed: int) -> int:
        """The seed of the donors' generator for this what-if on this flight."""
        return zlib.crc32(f"{flight_seed}:{self.label}".encode())


def parse_whatifs(text: str | tuple[str, ...]) -> tuple[WhatIf, ...]:
    """Comma-separated what-ifs (or a tuple of them); empty or `none` for none. ValueError for
    an empty item between commas or a what-if given twice."""
    items = [i.strip() for i in (text.split(",") if isinstance(text, str) else list(text))]
    if items in ([""], ["none"], []):
        return ()
    if "" in items:
        raise ValueError(f"what-ifs {','.join(items)!r}: an empty one between commas")
    whatifs = tuple(WhatIf.parse(t) for t in items)
    labels = [w.label for w in whatifs]
    twice = sorted({x for x in labels if labels.count(x) > 1})
    if twice:
        raise ValueError(f"what-if {twice[0]} is given twice")
    return whatifs


class InterveningPilot:
    """A wrapped policy under a what-if: inside the window it flies Y_{pair<-concept}.

    Counts, for the flight it flies, the steps it intervened on (`swapped`) and those of them
    on which the geometry already labelled the pair as the concept (`already`), where the swap
    only redraws the pair's concept vectors from its own group.
    """

    def __init__(
        self,
        policy: WrappedPolicy,
        references: References,
        whatif: WhatIf,
        lead_rule: str,
        samples: int,
        seed: int,
    ) -> None:
        self.policy, self.references, self.whatif = policy, references, whatif
        self.lead_rule, self.samples = lead_rule, samples
        self.generator = torch.Generator().manual_seed(seed)
        self.swapped = self.already = 0

    def latent(self, x: np.ndarray) -> np.ndarray:
        return self.policy.latent(x)

    def head(self, z: np.ndarray) -> np.ndarray:
        return self.policy.head(z)

    def in_window(self, t_s: float) -> bool:
        return self.whatif.start_s - _EPS_S <= t_s < self.whatif.end_s - _EPS_S

    @torch.no_grad()
    def head_at(self, z: np.ndarray, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        if not self.in_window(info["t_s"]):
            return self.head(z[None])[0]
        w = self.whatif
        treatment = treatment_of(info["lead"], info["chase"], info["aspect_deg"], self.lead_rule)
        self.swapped += 1
        self.already += int(treatment[0, w.pair] == w.first)
        target = treatment.copy()
        target[0, w.pair] = w.first
        model = self.policy.model
        mediators = model(torch.as_tensor(np.asarray(z, np.float32)[None])).c
        covariates = self.references.reference.covariates
        x = torch.as_tensor(np.asarray(obs)[None], dtype=covariates.dtype)
        y = intervene(
            model.spec,
            self.references,
            x,
            mediators,
            torch.as_tensor(target),
            w.pair,
            self.samples,
            self.generator,
        )
        return y[0].numpy()
