"""Interventional mediation by calipered kernel matching (appendix E of the paper).

Donors come from the treatment groups' reference sets (ccwnet.references: calipered kernel
matching on the covariates).

Hybrids swap a whole pair's blocks: Y_{p<-p'} takes pair p's two blocks from donors of the group
with pair p flipped; Y_both takes every pair's blocks from its own, independent donors. Then
TE = Y_obs - Y_both, Delta_p = Y_obs - Y_{p<-p'}, IE of the pair's active concept = Delta_p (0 for
the inactive one), IE_mu = TE - sum_j IE_j and phi_mu = <IE_mu, TE> / |TE|^2. The estimates are
vectorised over queries (in chunks) and draws.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch

from ccwnet.references import (
    Decoder,
    DonorPool,
    Generators,
    References,
    ReferenceSet,
    draw_from,
    draw_pool,
    pick,
    treatment_codes,
)
from ccwnet.spec import ConceptSpec

__all__ = [
    "Effects",
    "effects_from_features",
    "effects_from_pool",
    "indirect_from_features",
    "intervene",
    "interventional_effects",
    "split_decoder",
]

_TINY = 1e-12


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


def _swap_deltas(spec, combine, donor_features, features, y_obs, pool, samples, generator):
    """(.., B, P, A) per pair, Y_obs - Y_{p<-p'}: pair p's blocks from `samples` pool donors."""
    single = [pick(d, samples, generator) for d in pool.single]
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
    both = {p: pick(d, samples, generator) for p, d in enumerate(pool.both)}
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
    donors, _ = draw_from(reference, covariates, treatment_codes(target), samples, generator)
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
