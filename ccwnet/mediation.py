"""Interventional mediation by calipered kernel matching (appendix E of the paper).

Samples are grouped by treatment (one boolean per concept pair, coded as bits). For a query with
covariates C* and a target group a', mediators are drawn from a' 's reference rows near C*:
covariates standardised within a', D_i = |C~* - C~_i|^2 / p, eligible if D_i <= caliper^2,
weights proportional to exp(-D_i / (2 tau^2)) on the eligible set (nearest neighbour when it is
empty), S draws with replacement (by inverse CDF, compiled: ccwnet.matching).

Hybrids swap a whole pair's blocks: Y_{p<-p'} takes pair p's two blocks from donors of the group
with pair p flipped; Y_both takes every pair's blocks from its own, independent donors. Then
TE = Y_obs - Y_both, Delta_p = Y_obs - Y_{p<-p'}, IE of the pair's active concept = Delta_p (0 for
the inactive one), IE_mu = TE - sum_j IE_j and phi_mu = <IE_mu, TE> / |TE|^2. The estimates are
vectorised over queries (in chunks) and draws.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ccwnet.matching import match_rows
from ccwnet.spec import ConceptSpec

__all__ = [
    "DIAGNOSTICS",
    "DonorPool",
    "Effects",
    "Matches",
    "NoOverlapError",
    "ReferenceSet",
    "References",
    "draw_pool",
    "effects_from_features",
    "effects_from_pool",
    "indirect_from_features",
    "intervene",
    "interventional_effects",
    "split_decoder",
    "treatment_codes",
]

Decoder = Callable[[torch.Tensor], torch.Tensor]
"""Concept vectors (n, J, d) -> actions (n, A); a `ccwnet.Stack` is one too, whose block
features let a hybrid swap features instead of running the whole head (see split_decoder)."""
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
_TINY = 1e-12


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


class Effects(NamedTuple):
    """Interventional effects of a batch."""

    te: torch.Tensor
    """(B, A) total effect Y_obs - Y_both."""
    ie: torch.Tensor
    """(B, J, A) per-concept indirect effects; zero for inactive concepts."""
    ie_mu: torch.Tensor
    """(B, A) residual interaction TE - sum_j IE_j."""
    phi_mu: torch.Tensor
    """(B,) signed interaction share <IE_mu, TE> / |TE|^2."""
    diagnostics: dict[str, float]
    """DIAGNOSTICS, by name."""


def _draw_all(
    reference: ReferenceSet,
    covariates: torch.Tensor,
    codes: torch.Tensor,
    flip: int,
    samples: int,
    generator: torch.Generator | None,
) -> tuple[torch.Tensor, list[Matches]]:
    """Donors (B, S) from each query's group with bit `flip` toggled."""
    return _draw_from(reference, covariates, codes ^ (1 << flip), samples, generator)


def _draw_from(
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


def split_decoder(decoder: Decoder, mediators: torch.Tensor) -> tuple[Callable, Callable]:
    """(features, combine) of a decoder, for mediators of mediators' shape: a `ccwnet.Stack`'s
    own (block features; a single row set (B, J, d) given to a stack of one gets the member
    axis added and dropped), or identity and the callable itself for any other decoder."""
    if not hasattr(decoder, "features"):
        return (lambda c: c), decoder
    if mediators.dim() == 3:
        return (
            lambda c: decoder.features(c.unsqueeze(0))[0],
            lambda f: decoder.combine(f.unsqueeze(0))[0],
        )
    return decoder.features, decoder.combine


def _rows(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """features (.., N, J, F) at rows idx ((B, S), or (.., B, S) per member), as (.., B S, J F):
    one gather of whole rows from a flat table (faster than indexing the row axis of a
    stacked tensor)."""
    *lead, N, J, F = features.shape
    table = features.reshape(-1, J * F)
    offsets = torch.arange(math.prod(lead), device=idx.device).view(*lead, 1) * N
    rows = offsets + idx.expand(*lead, *idx.shape[-2:]).reshape(*lead, -1)
    return torch.nn.functional.embedding(rows.reshape(-1), table).view(*lead, -1, J * F)


def _donor_table(
    spec: ConceptSpec, lead: int, donors: dict[int, torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    """The donors as (M, B, S, P) rows, and (J,) which of them block j takes (-1: its own)."""
    first = next(iter(donors.values()))
    shape = (lead, *first.shape[-2:])
    rows = torch.stack([idx.expand(shape) for idx in donors.values()], dim=-1)
    block_pair = torch.full((spec.num_concepts,), -1, dtype=torch.long)
    for i, p in enumerate(donors):
        block_pair[spec.blocks(p)] = i
    return rows, block_pair


def _hybrid_mean(
    spec: ConceptSpec,
    combine: Callable[[torch.Tensor], torch.Tensor],
    features: torch.Tensor,
    donor_features: torch.Tensor,
    donors: dict[int, torch.Tensor],
) -> torch.Tensor:
    """Mean over draws of combine(features with pair p's blocks from donors[p], for each p).

    features (.., B, J, F) of the queries, donor_features (.., N, J, F) of the reference rows
    (the leading axes: none, or the members of a stack); donors[p] (B, S) positions among
    the N rows, or (.., B, S) per member."""
    *lead, B, J, F = features.shape
    S = next(iter(donors.values())).shape[-1]
    compiled = getattr(getattr(combine, "__self__", None), "hybrid_mean", None)
    if compiled is not None and len(lead) == 1:
        y = compiled(features, donor_features, *_donor_table(spec, lead[0], donors))
        if y is not None:
            return y
    hybrid = features.new_empty(*lead, B, S, J, F)
    hybrid.copy_(features.unsqueeze(-3))
    for p, idx in donors.items():
        blocks = spec.blocks(p)
        hybrid[..., blocks, :] = _rows(donor_features, idx).view(*lead, B, S, J, F)[..., blocks, :]
    y = combine(hybrid.view(*lead, B * S, J, F))
    return y.view(*lead, B, S, -1).mean(dim=-2)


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


def _pick(
    donors: torch.Tensor, samples: int, generator: Generators, members: int = 0
) -> torch.Tensor:
    """`samples` distinct pool entries per query (i.i.d. draws stay i.i.d. draws), (B, S); with
    a generator per member, each member's own, (M, B, S)."""
    if samples == donors.shape[1]:
        return donors
    if samples > donors.shape[1]:
        raise ValueError(f"a pool of {donors.shape[1]} cannot give {samples} draws")
    if isinstance(generator, list):
        return torch.stack([_pick(donors, samples, g) for g in generator])
    noise = torch.rand(donors.shape, generator=generator, device=donors.device)
    return donors.gather(1, noise.argsort(dim=1)[:, :samples])


def _swap_deltas(spec, combine, donor_features, features, y_obs, pool, samples, generator):
    """(.., B, P, A) per pair, Y_obs - Y_{p<-p'}: pair p's blocks from `samples` pool donors."""
    single = [_pick(d, samples, generator) for d in pool.single]
    return torch.stack(
        [
            y_obs - _hybrid_mean(spec, combine, features, donor_features, {p: d})
            for p, d in enumerate(single)
        ],
        dim=-2,
    )


def _to_active(spec: ConceptSpec, deltas: torch.Tensor, treatment: torch.Tensor) -> torch.Tensor:
    """spec.to_active over (.., B, P, A) deltas, the leading axes kept."""
    lead = deltas.shape[:-3]
    flat = deltas.reshape(-1, *deltas.shape[-2:])
    t = treatment.expand(*lead, *treatment.shape[-2:]).reshape(-1, treatment.shape[-1])
    return spec.to_active(flat, t).view(*lead, deltas.shape[-3], spec.num_concepts, -1)


@torch.no_grad()
def indirect_from_features(
    spec: ConceptSpec,
    combine: Callable[[torch.Tensor], torch.Tensor],
    donor_features: torch.Tensor,
    treatment: torch.Tensor,
    features: torch.Tensor,
    pool: DonorPool,
    samples: int = 8,
    generator: Generators = None,
) -> torch.Tensor:
    """IE_j alone, (.., B, J, A), from the decoder's block features (see split_decoder) of the
    queries and of the donor rows: all that alignment targets need, without the joint swap
    behind TE (two thirds of the decoder calls with two pairs)."""
    return _indirect(
        spec,
        combine,
        donor_features,
        treatment,
        features,
        combine(features),
        pool,
        samples,
        generator,
    )


def _indirect(
    spec: ConceptSpec,
    combine: Callable[[torch.Tensor], torch.Tensor],
    donor_features: torch.Tensor,
    treatment: torch.Tensor,
    features: torch.Tensor,
    y_obs: torch.Tensor,
    pool: DonorPool,
    samples: int,
    generator: Generators,
) -> torch.Tensor:
    deltas = _swap_deltas(spec, combine, donor_features, features, y_obs, pool, samples, generator)
    return _to_active(spec, deltas, treatment)  # a pair's swap effect belongs to its active concept


@torch.no_grad()
def effects_from_features(
    spec: ConceptSpec,
    combine: Callable[[torch.Tensor], torch.Tensor],
    donor_features: torch.Tensor,
    treatment: torch.Tensor,
    features: torch.Tensor,
    pool: DonorPool,
    samples: int = 8,
    generator: Generators = None,
) -> Effects:
    """TE, IE_j, IE_mu and phi_mu, (.., B, ...), from block features, donors from a pool."""
    y_obs = combine(features)
    ie = _indirect(
        spec, combine, donor_features, treatment, features, y_obs, pool, samples, generator
    )
    both = {p: _pick(d, samples, generator) for p, d in enumerate(pool.both)}
    te = y_obs - _hybrid_mean(spec, combine, features, donor_features, both)
    ie_mu = te - ie.sum(dim=-2)
    phi_mu = (ie_mu * te).sum(-1) / ((te * te).sum(-1) + _TINY)
    return Effects(te, ie, ie_mu, phi_mu, pool.diagnostics)


@torch.no_grad()
def effects_from_pool(
    spec: ConceptSpec,
    decoder: Decoder,
    donor_mediators: torch.Tensor,
    treatment: torch.Tensor,
    mediators: torch.Tensor,
    pool: DonorPool,
    samples: int = 8,
    generator: Generators = None,
) -> Effects:
    """Effects with donors taken from a pool; donor_mediators are the reference set's current
    concept vectors (indexed as the pool's donors)."""
    features, combine = split_decoder(decoder, mediators)
    return effects_from_features(
        spec,
        combine,
        features(donor_mediators),
        treatment,
        features(mediators),
        pool,
        samples,
        generator,
    )


@torch.no_grad()
def intervene(
    spec: ConceptSpec,
    references: References,
    covariates: torch.Tensor,
    mediators: torch.Tensor,
    target: torch.Tensor,
    pair: int,
    samples: int = 8,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Y_{p<-target}: the action with pair p's blocks swapped for donors' (the swap behind
    IE_j), (B, A).

    For each query row (covariates, its (B, J, d) mediators), `samples` donors are matched in
    the group `target` (B, P) names; the result is the mean over them of the decoder's action
    on the mediators with pair p's two blocks taken from the donor. Flying it is intervening
    on the pair in closed loop.
    """
    reference, decoder = references
    donors, _ = _draw_from(reference, covariates, treatment_codes(target), samples, generator)
    # Only the drawn rows' features are read: features are row by row, and computing them for
    # the whole reference set made each closed-loop step cost ~0.1 s on the paper profile.
    drawn, rows = torch.unique(donors, return_inverse=True)
    features, combine = split_decoder(decoder, mediators)
    return _hybrid_mean(
        spec, combine, features(mediators), features(reference.mediators[drawn]), {pair: rows}
    )


@torch.no_grad()
def interventional_effects(
    spec: ConceptSpec,
    decoder: Decoder,
    reference: ReferenceSet,
    covariates: torch.Tensor,
    treatment: torch.Tensor,
    mediators: torch.Tensor,
    samples: int = 8,
    generator: torch.Generator | None = None,
) -> Effects:
    """TE, IE_j, IE_mu, phi_mu and diagnostics for a batch of queries (see the module docstring).

    spec gives the pairs' block layout; decoder maps mediators (n, J, d) to actions (n, A): the
    frozen decoder saved with `reference`.
    The direct path: fresh draws for this call (`draw_pool` + `effects_from_pool` is the fast
    path that reuses matches across refreshes).
    """
    pool = draw_pool(reference, covariates, treatment, samples, generator)
    return effects_from_pool(
        spec, decoder, reference.mediators, treatment, mediators, pool, samples, generator
    )
