"""What a trained wrapper says and how well: per-row explanations (Da_j against IE_j), fit
metrics and causal alignment on held-out rows, against references built from the training rows.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

from ccwnet.config import TrainConfig
from ccwnet.dataset import Dataset
from ccwnet.mediation import effects_from_features, split_decoder
from ccwnet.model import CCWNet
from ccwnet.references import DonorPool, References, ReferenceSet, draw_pool
from ccwnet.spec import ConceptSpec

__all__ = [
    "Explanation",
    "cosine",
    "evaluate",
    "explain",
    "final_references",
    "fit_metrics",
    "held_out_metrics",
]


def cosine(u: torch.Tensor, v: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """cos(u, v) over the last axis, <u, v> / (|u| |v| + eps)."""
    return (u * v).sum(-1) / (u.norm(dim=-1) * v.norm(dim=-1) + eps)


@torch.no_grad()
def _predict(model: CCWNet, z: torch.Tensor, chunk: int = 8192):
    outs = [model(z[i : i + chunk]) for i in range(0, len(z), chunk)]
    return tuple(torch.cat(parts) for parts in zip(*outs, strict=True))


class Explanation(NamedTuple):
    """Per row: what the wrapper does and, given references, what the data say it should."""

    y_hat: torch.Tensor
    """(N, A) the wrapper's action."""
    scores: torch.Tensor
    """(N, P) per pair, > 0 = the pair's first concept is the active one."""
    lengths: torch.Tensor
    """(N, J) concept vector lengths |c_j|."""
    effects: torch.Tensor
    """(N, J, A) local effects Da_j."""
    ie: torch.Tensor
    """(N, J, A) interventional indirect effects IE_j (zero for concepts the treatment makes
    inactive)."""
    phi_mu: torch.Tensor
    """(N,) interaction share."""
    cos: torch.Tensor
    """(N, J) cos(Da_j, IE_j)."""
    active: torch.Tensor
    """(N, J) the concepts the treatment makes active (none on a row with an unlabelled pair)."""
    diagnostics: dict[str, float]
    """The overlap diagnostics of the matches."""


def explain(
    model: CCWNet,
    data: Dataset,
    cfg: TrainConfig,
    references: References,
    generator: torch.Generator | None = None,
    pool: DonorPool | None = None,
    chunk: int = 4096,
) -> Explanation:
    """Every row's concepts, Da_j and IE_j, the latter matched against (reference, frozen decoder).

    Donors come from `pool` when given, else are drawn now."""
    model.eval()
    s, c, y_hat = _predict(model, data.z)
    reference, decoder = references
    if pool is None:
        pool = draw_pool(reference, data.x, data.treatment, cfg.samples, generator)
    features, combine = split_decoder(decoder, c)
    donor_features = features(reference.mediators)
    ies, phis = [], []
    for i in range(0, len(data), chunk):
        sl = slice(i, i + chunk)
        eff = effects_from_features(
            model.spec,
            combine,
            donor_features,
            data.treatment[sl],
            features(c[sl]),
            pool.take(sl),
            cfg.samples,
            generator,
        )
        ies.append(eff.ie)
        phis.append(eff.phi_mu)
    ie, phi = torch.cat(ies), torch.cat(phis)
    effects = torch.cat(
        [model.local_effects(s[i : i + chunk]).detach() for i in range(0, len(s), chunk)]
    )
    return Explanation(
        y_hat,
        model.concept_scores(s, c),
        c.norm(dim=-1),
        effects,
        ie,
        phi,
        cosine(effects, ie),
        model.spec.active_mask(data.treatment) & data.complete[:, None],
        pool.diagnostics,
    )


def evaluate(
    model: CCWNet,
    data: Dataset,
    cfg: TrainConfig,
    references: References | None = None,
    generator: torch.Generator | None = None,
    pool: DonorPool | None = None,
) -> dict[str, Any]:
    """MSE, per-pair accuracy and, given (reference, frozen decoder), causal alignment of data.

    Alignment: mean over rows and active concepts of cos(Da_j, IE_j) (see `explain`); also per
    concept, the alignment loss (per row, the sum over active concepts of 1 - cos, averaged),
    phi_mu and the overlap diagnostics.
    """
    model.eval()
    if references is None:
        s, c, y_hat = _predict(model, data.z)
        return fit_metrics(model.spec, data, y_hat, model.concept_scores(s, c))
    ex = explain(model, data, cfg, references, generator, pool)
    out = fit_metrics(model.spec, data, ex.y_hat, ex.scores)
    out.update(alignment_metrics(model.spec, ex.cos, ex.active, ex.phi_mu))
    out.update(ex.diagnostics)
    return out


def alignment_metrics(
    spec: ConceptSpec, cos: torch.Tensor, active: torch.Tensor, phi_mu: torch.Tensor
) -> dict[str, float]:
    """Mean active cos, the alignment loss, cos per concept and mean phi_mu of rows (N, J)."""
    out = {
        "alignment": float(cos[active].mean()),
        "align_loss": float(torch.where(active, 1.0 - cos, 0.0).sum(-1).mean()),
    }
    for j, name in enumerate(spec.names):
        mine = active[:, j]
        out[f"cos_{name}"] = float(cos[mine, j].mean()) if mine.any() else float("nan")
    out["phi_mu"] = float(phi_mu.mean())
    return out


def fit_metrics(spec: ConceptSpec, data: Dataset, y_hat: torch.Tensor, scores: torch.Tensor):
    """MSE; per pair, accuracy on the rows where the pair is labelled (acc_) and on all rows
    against the treatment (acc_all_: the same unless some rows are unlabelled)."""
    out: dict[str, Any] = {"mse": float(((y_hat - data.y) ** 2).mean())}
    correct = (scores > 0) == data.treatment
    labelled = data.pair_labelled
    for p, pair in enumerate(spec.pairs):
        name = f"{pair[0]}_{pair[1]}"
        mine = correct[labelled[:, p], p]
        out[f"acc_{name}"] = float(mine.double().mean()) if len(mine) else float("nan")
        out[f"acc_all_{name}"] = float(correct[:, p].double().mean())
    return out


def final_references(model: CCWNet, cfg: TrainConfig, train: Dataset) -> References:
    """The references held-out rows are matched against after training: every training row
    with every pair labelled, with the model's concept vectors, and a frozen copy of its decoder."""
    train = train.to(_device(model))
    train = train.take(torch.nonzero(train.complete).flatten())
    med = _predict(model, train.z)[1]
    ref = ReferenceSet.build(train.x, train.treatment, med, cfg.caliper, cfg.tau)
    return References(ref, model.frozen_decoder())


def _device(model: CCWNet) -> torch.device:
    return next(model.parameters()).device


def held_out_metrics(
    model: CCWNet,
    cfg: TrainConfig,
    train: Dataset,
    test: Dataset,
    references: References | None = None,
    pool: DonorPool | None = None,
) -> dict:
    """`evaluate` on held-out rows against final_references (built from train unless given),
    with the run's seed; pool: the test rows' donors (e.g. `Donors.test`), else drawn now."""
    references = references or final_references(model, cfg, train)
    device = _device(model)
    return evaluate(
        model,
        test.to(device),
        cfg,
        references=references,
        generator=torch.Generator(device=device).manual_seed(cfg.seed),
        pool=pool,
    )
