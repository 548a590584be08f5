"""Treatment-group reference sets and the donors drawn from them (appendix E of the paper).

Samples are grouped by treatment (one boolean per concept pair, coded as bits). A reference set
holds every complete row's covariates C and mediators M; for a query with covariates C* and a
target group a', donors are drawn from a' 's rows near C*: covariates standardised within a',
D_i = |C~* - C~_i|^2 / p, eligible if D_i <= caliper^2, weights proportional to
exp(-D_i / (2 tau^2)) on the eligible set (nearest neighbour when it is empty), S draws with
replacement (by inverse CDF, compiled: ccwnet.matching). What the swapped mediators do to the
action is ccwnet.mediation's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ccwnet.matching import match_rows

__all__ = [
    "DIAGNOSTICS",
    "Decoder",
    "DonorPool",
    "Generators",
    "Matches",
    "NoOverlapError",
    "ReferenceSet",
    "References",
    "draw_from",
    "draw_pool",
    "pick",
    "summarize",
    "treatment_codes",
]

Decoder = Callable[[torch.Tensor], torch.Tensor]
"""Concept vectors (n, J, d) -> actions (n, A); a `ccwnet.Stack` is one too, whose block
features let a hybrid swap features instead of running the whole head (see
ccwnet.mediation.split_decoder)."""
DIAGNOSTICS = (
    "coverage",
    "accepts_per_sample",
    "accepts_fraction",
    "ess",
    "fallback_rate",
    "dist_min",
    "dist_median",
    "dist_p90",
)
"""The overlap diagnostics `summarize` reports (appendix D.3.3), in its order: accepts_per_sample
is the mean count of eligible donors per query, accepts_fraction that count over the target
group's size (the paper's "accepts per sample", a fraction)."""


class NoOverlapError(ValueError):
    """A treatment group has no reference rows, so nothing can be matched to it."""


def treatment_codes(treatment: torch.Tensor) -> torch.Tensor:
    """(N, P) booleans -> (N,) group codes sum_p treatment[:, p] * 2^p."""
    weights = 2 ** torch.arange(treatment.shape[1], device=treatment.device)
    return (treatment.long() * weights).sum(dim=1)


class Matches(NamedTuple):
    """Donors drawn for a batch of queries, with what the diagnostics need."""

    donors: torch.Tensor
    """(B, S) row indices into the reference set's rows."""
    accepts: torch.Tensor
    """(B,) eligible neighbours per query."""
    group_size: int
    """Rows of the target group the donors come from."""
    ess: torch.Tensor
    """(B,) 1 / sum w^2 of each query's weights."""
    distances: torch.Tensor
    """Distances D of eligible (query, neighbour) pairs, flattened: of every 8th query, an even
    stride of the group's rows (ccwnet.matching.DISTANCE_ROWS), for the quantiles."""
    closest: torch.Tensor
    """(B,) each query's smallest eligible distance D (inf: none eligible)."""


@dataclass
class ReferenceSet:
    """Reference rows grouped by treatment, each group with its standardisation statistics."""

    covariates: torch.Tensor
    """(N, p) covariates C of the reference rows."""
    treatment: torch.Tensor
    """(N, P) booleans."""
    mediators: torch.Tensor
    """(N, J, d) concept vectors M of the rows (re-read from the model at each refresh)."""
    caliper: float
    tau: float
    rows: dict[int, torch.Tensor]
    """Group code -> row indices of that group."""
    standardized: dict[int, torch.Tensor]
    """Group code -> (N_g, p) covariates standardised within the group, in float64."""
    mean: dict[int, torch.Tensor]
    std: dict[int, torch.Tensor]

    @classmethod
    def build(
        cls,
        covariates: torch.Tensor,
        treatment: torch.Tensor,
        mediators: torch.Tensor,
        caliper: float = 1.5,
        tau: float = 0.25,
    ) -> ReferenceSet:
        """Group the rows by treatment and standardise covariates within each group."""
        codes = treatment_codes(treatment)
        n_groups = 2 ** treatment.shape[1]
        rows, standardized, mean, std = {}, {}, {}, {}
        for g in range(n_groups):
            idx = torch.nonzero(codes == g).flatten()
            if len(idx) == 0:
                raise NoOverlapError(
                    f"treatment group {g} has no reference rows: no overlap to match on"
                )
            x = covariates[idx]
            mu = x.mean(0)
            sigma = x.std(0, unbiased=False).clamp_min(1e-6)
            rows[g], mean[g], std[g] = idx, mu, sigma
            standardized[g] = ((x - mu) / sigma).double()
        return cls(
            covariates, treatment.bool(), mediators, caliper, tau, rows, standardized, mean, std
        )

    def with_mediators(self, mediators: torch.Tensor) -> ReferenceSet:
        """The same rows and matching, with mediators re-read from a model."""
        return ReferenceSet(
            self.covariates,
            self.treatment,
            mediators,
            self.caliper,
            self.tau,
            self.rows,
            self.standardized,
            self.mean,
            self.std,
        )

    def match(
        self,
        covariates: torch.Tensor,
        group: int,
        samples: int,
        generator: torch.Generator | None = None,
    ) -> Matches:
        """Draw `samples` donors from `group` for each query row of covariates (ccwnet.matching,
        on the CPU whatever the tensors' device; as many threads as torch's).

        Distances and weights are float64. Two float32 builds of the default profile's donors
        from the same inputs, in different processes, differed in 314 of their 11.4 M draws
        (all in fold 0's first pair), and a draw that lands on another donor changes every
        causal run trained on it. Rounding in the distances is the one input to the draws that
        can vary; in float64 it sits some 1e-16 of a weight, far below where a draw turns."""
        ref = self.standardized[group].cpu().numpy()
        q = ((covariates - self.mean[group]) / self.std[group]).double().cpu().numpy()
        device = generator.device if generator is not None else torch.device("cpu")
        uniforms = torch.rand(
            len(q), samples, generator=generator, dtype=torch.float64, device=device
        )
        draws, accepts, ess, closest, kept = match_rows(
            ref, q, uniforms.cpu().numpy(), self.caliper, self.tau, torch.get_num_threads()
        )
        home, dtype = covariates.device, covariates.dtype
        return Matches(
            self.rows[group][torch.from_numpy(draws).to(home)],
            torch.from_numpy(accepts).to(home),
            len(ref),
            torch.from_numpy(ess).to(home, dtype),
            torch.from_numpy(kept).to(home, dtype),
            torch.from_numpy(closest).to(home, dtype),
        )


class References(NamedTuple):
    """What interventional estimates are matched against: reference rows and the frozen
    decoder that turns their (hybrid) concept vectors into actions."""

    reference: ReferenceSet
    decoder: Decoder


def _draw_all(
    reference: ReferenceSet,
    covariates: torch.Tensor,
    codes: torch.Tensor,
    flip: int,
    samples: int,
    generator: torch.Generator | None,
) -> tuple[torch.Tensor, list[Matches]]:
    """Donors (B, S) from each query's group with bit `flip` toggled."""
    return draw_from(reference, covariates, codes ^ (1 << flip), samples, generator)


def draw_from(
    reference: ReferenceSet,
    covariates: torch.Tensor,
    targets: torch.Tensor,
    samples: int,
    generator: torch.Generator | None,
) -> tuple[torch.Tensor, list[Matches]]:
    """Donors (B, S) for each query from its target group (codes)."""
    donors = torch.empty(len(targets), samples, dtype=torch.long, device=targets.device)
    matches = []
    for g in torch.unique(targets).tolist():
        idx = torch.nonzero(targets == g).flatten()
        m = reference.match(covariates[idx], g, samples, generator)
        donors[idx] = m.donors
        matches.append(m)
    return donors, matches


def summarize(matches: list[Matches]) -> dict[str, float]:
    """Overlap diagnostics (appendix D.3.3) pooled over queries."""
    accepts = torch.cat([m.accepts for m in matches]).double()
    fraction = torch.cat([m.accepts.double() / m.group_size for m in matches])
    ess = torch.cat([m.ess for m in matches]).double()
    dist = torch.cat([m.distances for m in matches]).double()
    closest = torch.cat([m.closest for m in matches]).double()
    closest = closest[torch.isfinite(closest)]
    covered = (accepts > 0).double().mean().item()
    # torch.quantile takes at most ~16M values; an even stride over the pool keeps it faithful.
    dist_q = dist[:: max(1, -(-len(dist) // 1_000_000))]
    quantiles = (
        torch.quantile(
            dist_q, torch.tensor([0.5, 0.9], dtype=dist.dtype, device=dist.device)
        ).tolist()
        if len(dist)
        else [float("nan")] * 2
    )
    return {
        "coverage": covered,
        "accepts_per_sample": accepts.mean().item(),
        "accepts_fraction": fraction.mean().item(),
        "ess": ess.mean().item(),
        "fallback_rate": 1.0 - covered,
        "dist_min": closest.min().item() if len(closest) else float("nan"),
        "dist_median": quantiles[0],
        "dist_p90": quantiles[1],
    }


class DonorPool(NamedTuple):
    """Donors drawn once per query: covariates never change, so neither do the matches."""

    single: tuple[torch.Tensor, ...]
    """Per pair, (B, K) donors for swapping that pair alone."""
    both: tuple[torch.Tensor, ...]
    """Per pair, (B, K) independent donors for the joint swap."""
    diagnostics: dict[str, float]

    def take(self, idx: torch.Tensor | slice) -> DonorPool:
        """The pool of a subset of the queries (diagnostics kept whole)."""
        return DonorPool(
            tuple(d[idx] for d in self.single), tuple(d[idx] for d in self.both), self.diagnostics
        )


@torch.no_grad()
def draw_pool(
    reference: ReferenceSet,
    covariates: torch.Tensor,
    treatment: torch.Tensor,
    size: int,
    generator: torch.Generator | None = None,
) -> DonorPool:
    """`size` single-swap and `size` joint-swap donors per query and pair, i.i.d. from the kernel."""
    codes = treatment_codes(treatment)
    single, both, matches = [], [], []
    for p in range(treatment.shape[1]):
        donors, m = _draw_all(reference, covariates, codes, p, 2 * size, generator)
        single.append(donors[:, :size])
        both.append(donors[:, size:])
        matches += m
    return DonorPool(tuple(single), tuple(both), summarize(matches))


Generators = torch.Generator | None | list[torch.Generator]
"""One generator, or one per member of a stack (draws that never depend on the other members)."""


def pick(
    donors: torch.Tensor, samples: int, generator: Generators, members: int = 0
) -> torch.Tensor:
    """`samples` distinct pool entries per query (i.i.d. draws stay i.i.d. draws), (B, S); with
    a generator per member, each member's own, (M, B, S)."""
    if samples == donors.shape[1]:
        return donors
    if samples > donors.shape[1]:
        raise ValueError(f"a pool of {donors.shape[1]} cannot give {samples} draws")
    if isinstance(generator, list):
        return torch.stack([pick(donors, samples, g) for g in generator])
    noise = torch.rand(donors.shape, generator=generator, device=donors.device)
    return donors.gather(1, noise.argsort(dim=1)[:, :samples])
