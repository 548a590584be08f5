"""Training CCW-Net: imitation + concept supervision, then causal alignment (appendix D, E.6).

Loss = MSE(y_hat, y) + lambda_cls * L_cls + lambda_align * mean_b sum_j m_j (1 - cos(Da_j, IE_j)).
Alignment is off for the warm-up epochs. When it starts, the training rows are split into two
folds and each fold becomes a reference set (covariates, treatment, the current model's concept
vectors) with a frozen copy of the decoder; a fold's queries are matched only against the other
fold (cross-fitting). Every later epoch refreshes each reference set by re-reading the concept
vectors of a random share of its rows from the current model, and the decoder copy with them,
then recomputes the targets IE of every training row. Baseline runs (lambda_align = 0) build and
refresh the same references, so that both regimes report alignment the same way.
"""

from __future__ import annotations

import copy
import json
import pickle
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from ccwnet.concepts import ConceptSpec
from ccwnet.donors import Donors, build_donors
from ccwnet.mediation import (
    DonorPool,
    References,
    ReferenceSet,
    draw_pool,
    effects_from_pool,
    indirect_from_pool,
)
from ccwnet.model import CCWNet

__all__ = [
    "Dataset",
    "Explanation",
    "TrainConfig",
    "Trainer",
    "cosine",
    "evaluate",
    "explain",
    "final_references",
    "held_out_metrics",
    "load_model",
]


KEEP = ("last", "best")
"""The values of TrainConfig.keep."""


@dataclass(frozen=True)
class TrainConfig:
    """One CCW-Net run."""

    head: str = "cbm"
    """cbm, capsule or attention."""
    concept_dim: int = 8
    """Width d of each concept vector."""
    hidden: tuple[int, ...] = (64,)
    """Hidden widths of the concept module h."""
    capsules: int = 2
    """Action capsules K of the capsule head."""
    routing_iters: int = 3
    """Dynamic-routing iterations of the capsule head."""
    logit_scale: float = 1.0
    """Factor from a pair's block means of s to its concept logits (cbm and attention heads):
    see CCWNet.concept_loss."""
    epochs: int = 20
    """Training epochs."""
    warmup_epochs: int = 10
    """Epochs with lambda_align = 0 before alignment starts."""
    batch_size: int = 256
    """Minibatch size."""
    learning_rate: float = 1e-3
    """Adam step size."""
    lambda_cls: float = 1.0
    """Weight of the concept loss."""
    lambda_align: float = 0.05
    """Weight of the alignment loss after warm-up (0 = the baseline regime)."""
    samples: int = 8
    """Monte Carlo draws S per interventional estimate."""
    pool_size: int = 32
    """Donors matched once per query and pair, from which each refresh takes its S draws."""
    caliper: float = 1.5
    """Caliper delta on the standardised distance."""
    tau: float = 0.25
    """Kernel bandwidth."""
    refresh_fraction: float = 0.1
    """Partial replacement p per epoch. reference_model "polyak": the reference model moves a
    share p of the way to the current weights; "rows": the concept vectors of a share p of the
    reference rows are re-read from the current model (and the decoder copy replaced)."""
    reference_model: str = "polyak"
    """polyak: targets come from one lagged copy of the model (its concept vectors for every
    reference and query row, and its decoder), so that they stay consistent and move slowly;
    rows: the current model's decoder over reference rows re-read 10% at a time."""
    grad_clip: float = 0.0
    """Largest global gradient norm of a step (clipped above it); 0 = no clipping."""
    target_refresh: float = 1.0
    """Share of the training rows whose alignment targets are estimated anew at each aligning
    epoch after the first (the others keep theirs); every row at the first. 1 = all, always."""
    val_rows: int = 0
    """Validation rows the per-epoch alignment is estimated on: a random subset drawn once when
    alignment starts (MSE and accuracy always use every row); 0 = all."""
    keep: str = "last"
    """Which epoch's weights the run ends with: `last`, the final epoch's, or `best`, those of
    the aligning epoch with the lowest validation objective: imitation MSE + lambda_align x
    alignment loss, the two things a wrapper must do (for a baseline, lambda_align = 0: its
    MSE alone). The concept loss is left out: its validation value drifts up from the first
    aligning epoch in every run while accuracy stays flat (overconfidence on rows the latent
    cannot separate), and selecting by it picked the 11th to 17th of 20 epochs and cost
    attention 0.08 of test alignment (default profile)."""
    checkpoint_every: int = 5
    """Save a checkpoint every this many epochs (and at the end)."""
    seed: int = 0
    """Seed of initialisation, shuffling, folds and Monte Carlo draws (the trainer's own
    generators: torch's global one is never touched)."""
    device: str = "cpu"
    """torch device of the model, the data and every tensor the trainer makes."""

    def __post_init__(self) -> None:
        if not 0 <= self.warmup_epochs < self.epochs:
            raise ValueError("need 0 <= warmup_epochs < epochs (alignment must start)")
        if self.pool_size < self.samples:
            raise ValueError("pool_size must be at least samples")
        if self.reference_model not in ("polyak", "rows"):
            raise ValueError(f"reference_model must be polyak or rows, got {self.reference_model!r}")
        if not self.grad_clip >= 0.0:
            raise ValueError(f"grad_clip must be >= 0, got {self.grad_clip!r}")
        if not 0.0 < self.refresh_fraction <= 1.0:
            raise ValueError("refresh_fraction must be in (0, 1]")
        if not 0.0 < self.target_refresh <= 1.0:
            raise ValueError(f"target_refresh must be in (0, 1], got {self.target_refresh!r}")
        if self.val_rows < 0:
            raise ValueError(f"val_rows must be >= 0, got {self.val_rows!r}")
        if self.keep not in KEEP:
            raise ValueError(f"TrainConfig.keep must be one of {KEEP}, got {self.keep!r}")


class Dataset(NamedTuple):
    """Tensors of one split: latent z, covariates x, treatment (B, P) booleans, expert action y,
    and which pairs are labelled (B, P) booleans (None: every pair of every row).

    A pair that is unlabelled on a row (say, Climb/Dive in level flight) gives that row no
    concept loss for the pair; a row with any pair unlabelled is neither a donor nor scored for
    alignment, since its treatment group is not defined. It still counts for imitation.
    """

    z: torch.Tensor
    x: torch.Tensor
    treatment: torch.Tensor
    y: torch.Tensor
    labelled: torch.Tensor | None = None

    @classmethod
    def from_numpy(cls, z, x, treatment, y, device: str = "cpu", labelled=None) -> Dataset:
        f = lambda a: torch.tensor(np.asarray(a, np.float32), device=device)  # noqa: E731
        b = lambda a: torch.tensor(np.asarray(a, bool), device=device)  # noqa: E731
        return cls(f(z), f(x), b(treatment), f(y), None if labelled is None else b(labelled))

    def __len__(self) -> int:
        return len(self.z)

    @property
    def pair_labelled(self) -> torch.Tensor:
        """(B, P) booleans: the pairs labelled on each row."""
        if self.labelled is None:
            return torch.ones_like(self.treatment, dtype=torch.bool)
        return self.labelled.bool()

    @property
    def complete(self) -> torch.Tensor:
        """(B,) booleans: rows with every pair labelled (a treatment group, a donor, a target)."""
        return self.pair_labelled.all(dim=1)

    def take(self, idx: torch.Tensor) -> Dataset:
        return Dataset(*(None if t is None else t[idx] for t in self))

    def to(self, device: str | torch.device) -> Dataset:
        return Dataset(*(None if t is None else t.to(device) for t in self))


def cosine(u: torch.Tensor, v: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """cos(u, v) over the last axis, <u, v> / (|u| |v| + eps)."""
    return (u * v).sum(-1) / (u.norm(dim=-1) * v.norm(dim=-1) + eps)


def _frozen_decoder(model: CCWNet) -> Callable[[torch.Tensor], torch.Tensor]:
    snapshot = copy.deepcopy(model).eval()
    for p in snapshot.parameters():
        p.requires_grad_(False)
    return snapshot.decode


@torch.no_grad()
def _mediators(model: CCWNet, z: torch.Tensor, chunk: int = 8192) -> torch.Tensor:
    return torch.cat([model(z[i : i + chunk]).c for i in range(0, len(z), chunk)])


class _Fold(NamedTuple):
    rows: torch.Tensor  # indices into the training set
    reference: ReferenceSet
    decoder: Callable[[torch.Tensor], torch.Tensor]
    pool: DonorPool | None  # this fold's rows as queries, matched against the other fold


def _effects_in_chunks(spec: ConceptSpec, decoder, donor_mediators, data: Dataset, mediators,
                       pool: DonorPool, cfg: TrainConfig, gen, chunk: int = 4096):  # fmt: skip
    """IE (N, J, A) and phi_mu (N,) of every row, chunk by chunk, donors from the pool."""
    ies, phis = [], []
    for i in range(0, len(data), chunk):
        sl = slice(i, i + chunk)
        eff = effects_from_pool(spec, decoder, donor_mediators, data.treatment[sl], mediators[sl],
                                pool.take(sl), cfg.samples, gen)  # fmt: skip
        ies.append(eff.ie)
        phis.append(eff.phi_mu)
    return torch.cat(ies), torch.cat(phis)


def _indirect_in_chunks(spec: ConceptSpec, decoder, donor_mediators, treatment: torch.Tensor,
                        mediators, pool: DonorPool, cfg: TrainConfig, gen,
                        chunk: int = 4096) -> torch.Tensor:  # fmt: skip
    """IE (N, J, A) alone of every row, chunk by chunk, donors from the pool."""
    return torch.cat([
        indirect_from_pool(spec, decoder, donor_mediators, treatment[i : i + chunk],
                           mediators[i : i + chunk], pool.take(slice(i, i + chunk)), cfg.samples,
                           gen)
        for i in range(0, len(treatment), chunk)
    ])  # fmt: skip


def _pooled(diagnostics: list[tuple[int, dict[str, float]]]) -> dict[str, float]:
    """Overlap diagnostics of several query sets (their sizes, theirs) as one set's."""
    total = sum(m for m, _ in diagnostics)
    pooled = {key: sum(m * d[key] for m, d in diagnostics) / total for key in diagnostics[0][1]}
    pooled["dist_min"] = min(d["dist_min"] for _, d in diagnostics)
    return pooled


class Trainer:
    """Trains one CCWNet on a training split, logging per-epoch metrics on a validation split."""

    def __init__(
        self,
        spec: ConceptSpec,
        config: TrainConfig,
        train: Dataset,
        val: Dataset,
        checkpoint_dir: Path | None = None,
        progress: Callable[[dict[str, Any]], None] | None = None,
        donors: Donors | None = None,
    ) -> None:
        """donors: the folds and donor pools to align with, shared by the runs on one dataset
        (see ccwnet.donors); None: matched by this trainer, seeded by config.seed, when
        alignment starts."""
        self.spec, self.cfg = spec, config
        self.train, self.val = train.to(config.device), val.to(config.device)
        self.checkpoint_dir, self.progress = checkpoint_dir, progress
        self.model = CCWNet(
            train.z.shape[1], spec, config.head, config.concept_dim, train.y.shape[1],
            config.hidden, config.capsules, config.routing_iters,
            generator=torch.Generator().manual_seed(config.seed), logit_scale=config.logit_scale,
        ).to(config.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.learning_rate)
        self.gen = torch.Generator(device=config.device).manual_seed(config.seed)
        self.donors = donors
        self.folds: list[_Fold] = []
        self.targets: torch.Tensor | None = None
        """(N, J, A) IE_j of every training row (causal runs only: a baseline has no use for it)."""
        self.overlap: dict[str, float] = {}
        self.val_pool: DonorPool | None = None
        self.val_subset: torch.Tensor | None = None
        self.history: list[dict[str, Any]] = []
        self.best: tuple[float, int, dict[str, torch.Tensor]] | None = None
        """(validation objective, epoch, weights) of the best aligning epoch so far."""
        self.selected_epoch: int | None = None
        """The epoch whose weights the model holds once training is done."""

    # ------------------------------------------------------------ references
    def _build_folds(self) -> None:
        cfg, train = self.cfg, self.train
        if self.donors is None:
            self.donors = build_donors(train, self.val, None, cfg.caliper, cfg.tau, cfg.pool_size,
                                       cfg.seed)  # fmt: skip
        donors = self.donors
        if len(donors.val.single[0]) != len(self.val):
            raise ValueError(f"donors were matched for {len(donors.val.single[0])} validation "
                             f"rows, not {len(self.val)}")  # fmt: skip
        self.lagged = copy.deepcopy(self.model).eval().requires_grad_(False)
        med = _mediators(self.model, train.z)
        refs = [ReferenceSet.build(train.x[r], train.treatment[r], med[r], cfg.caliper, cfg.tau)
                for r in donors.folds]  # fmt: skip
        self.folds = [_Fold(rows, refs[k], self.lagged.decode, donors.train[k])
                      for k, rows in enumerate(donors.folds)]  # fmt: skip
        self.overlap = _pooled([(len(f.rows), f.pool.diagnostics) for f in self.folds])
        n_val = len(self.val)
        if 0 < cfg.val_rows < n_val:
            pick = torch.randperm(n_val, generator=self.gen, device=cfg.device)[: cfg.val_rows]
            self.val_subset = pick.sort().values
        else:
            self.val_subset = torch.arange(n_val, device=cfg.device)
        self.val_pool = donors.val.take(self.val_subset)

    def _refresh_folds(self) -> None:
        """Partial replacement: see TrainConfig.refresh_fraction and reference_model."""
        p = self.cfg.refresh_fraction
        if self.cfg.reference_model == "polyak":
            with torch.no_grad():
                for lag, cur in zip(self.lagged.parameters(), self.model.parameters(), strict=True):
                    lag.lerp_(cur, p)
            med = _mediators(self.lagged, self.train.z)
            decoder = self.lagged.decode
            for k, fold in enumerate(self.folds):
                self.folds[k] = fold._replace(reference=fold.reference.with_mediators(med[fold.rows]),
                                              decoder=decoder)  # fmt: skip
            return
        decoder = _frozen_decoder(self.model)
        for k, fold in enumerate(self.folds):
            n = len(fold.rows)
            pick = torch.randperm(n, generator=self.gen, device=self.cfg.device)
            pick = pick[: max(1, round(p * n))]
            med = fold.reference.mediators.clone()
            med[pick] = _mediators(self.model, self.train.z[fold.rows[pick]])
            self.folds[k] = fold._replace(reference=fold.reference.with_mediators(med),
                                          decoder=decoder)  # fmt: skip

    def _compute_targets(self) -> torch.Tensor:
        """IE of every training row, each fold's rows matched against the other fold."""
        source = self.lagged if self.cfg.reference_model == "polyak" else self.model
        med = _mediators(source, self.train.z)
        J, A = self.spec.num_concepts, self.train.y.shape[1]
        q = self.cfg.target_refresh
        if self.targets is None:
            ie = torch.zeros(len(self.train), J, A, device=self.cfg.device)
        else:
            ie = self.targets.clone()
        for k, fold in enumerate(self.folds):
            other, rows, pool = self.folds[1 - k], fold.rows, fold.pool
            assert pool is not None
            if self.targets is not None and q < 1.0:
                pick = torch.randperm(len(rows), generator=self.gen, device=self.cfg.device)
                pick = pick[: max(1, round(q * len(rows)))]
                rows, pool = rows[pick], pool.take(pick)
            ie[rows] = _indirect_in_chunks(self.spec, other.decoder, other.reference.mediators,
                                           self.train.treatment[rows], med[rows], pool,
                                           self.cfg, self.gen)  # fmt: skip
        return ie

    # --------------------------------------------------------------- epochs
    def fit(self, until: int | None = None) -> list[dict[str, Any]]:
        """Train on from the epochs done so far to epoch `until` (default cfg.epochs); returns
        the history (one dict per epoch)."""
        for epoch in range(len(self.history), self.cfg.epochs if until is None else until):
            start = time.perf_counter()
            aligning = epoch >= self.cfg.warmup_epochs
            if aligning:
                if not self.folds:
                    self._build_folds()
                else:
                    self._refresh_folds()
                if self.cfg.lambda_align > 0.0:
                    self.targets = self._compute_targets()
            train_mse, train_align = self._epoch(aligning)
            row = {"epoch": epoch, "aligning": aligning, "train_mse": train_mse,
                   "train_align_loss": train_align}  # fmt: skip
            row.update(self._validate(aligning))
            row["seconds"] = time.perf_counter() - start
            self.history.append(row)
            if aligning:
                self._track_best(row)
            if self.progress is not None:
                self.progress(row)
            last = epoch + 1 == self.cfg.epochs
            if self.checkpoint_dir is not None and ((epoch + 1) % self.cfg.checkpoint_every == 0 or last):
                self.save(self.checkpoint_dir / f"epoch{epoch + 1:03d}.pt")
            if last:
                self._select()
        return self.history

    def _track_best(self, row: dict[str, Any]) -> None:
        objective = row["val_objective"]
        if self.best is None or objective < self.best[0]:
            weights = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
            self.best = (objective, row["epoch"], weights)

    def _select(self) -> None:
        """End on the epoch cfg.keep names (the final checkpoint keeps the last epoch's)."""
        if self.cfg.keep == "best" and self.best is not None:
            self.model.load_state_dict(self.best[2])
            self.selected_epoch = self.best[1]
        else:
            self.selected_epoch = len(self.history) - 1

    def warm_state(self) -> dict[str, Any]:
        """Everything the next epoch depends on, before alignment starts: weights, optimizer
        moments, the generator and the history. Warm-up ignores lambda_align, so one warm-up
        serves both regimes: `restore` it into a trainer of either."""
        if self.folds:
            raise ValueError("alignment has started: the state is no longer a warm-up's")
        return {"model": copy.deepcopy(self.model.state_dict()),
                "optimizer": copy.deepcopy(self.optimizer.state_dict()),
                "generator": self.gen.get_state(), "history": copy.deepcopy(self.history)}  # fmt: skip

    def restore(self, state: dict[str, Any]) -> None:
        """Continue from a `warm_state` (of a trainer on the same data and settings but
        lambda_align): training on gives what this trainer would have given from scratch."""
        self.model.load_state_dict(state["model"])
        # Adam keeps the loaded moment tensors themselves and updates them in place: copy them,
        # or the warm state would move with the first run restored from it.
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self.gen.set_state(state["generator"])
        self.history = copy.deepcopy(state["history"])

    def _epoch(self, aligning: bool) -> tuple[float, float]:
        cfg, model, data = self.cfg, self.model, self.train
        model.train()
        order = torch.randperm(len(data), generator=self.gen, device=cfg.device)
        mse_sum = align_sum = 0.0
        use_align = aligning and cfg.lambda_align > 0.0
        for i in range(0, len(order), cfg.batch_size):
            idx = order[i : i + cfg.batch_size]
            batch = data.take(idx)
            z, t, y = batch.z, batch.treatment, batch.y
            out = model(z)
            imit = ((out.y - y) ** 2).mean()
            loss = imit + cfg.lambda_cls * model.concept_loss(out.s, out.c, t, batch.labelled)
            if use_align:
                assert self.targets is not None
                align = self._align_loss(out.s, out.y, self.targets[idx], t, batch.complete)
                loss = loss + cfg.lambda_align * align
                align_sum += float(align.detach()) * len(idx)
            self.optimizer.zero_grad()
            loss.backward()
            if cfg.grad_clip > 0.0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            self.optimizer.step()
            mse_sum += float(imit.detach()) * len(idx)
        n = len(order)
        return mse_sum / n, (align_sum / n if use_align else float("nan"))

    def _align_loss(
        self, s: torch.Tensor, y: torch.Tensor, ie: torch.Tensor, t: torch.Tensor,
        complete: torch.Tensor,
    ) -> torch.Tensor:
        mask = (self.spec.active_mask(t) & complete[:, None]).to(s.dtype)
        return (mask * (1.0 - cosine(self.model.local_effects(s, y), ie))).sum(-1).mean()

    def _validate(self, aligning: bool) -> dict[str, Any]:
        ref = None
        if aligning:  # validation queries against fold 0's references and decoder
            fold = self.folds[0]
            ref = References(fold.reference, fold.decoder)
        lagged = self.lagged if aligning and self.cfg.reference_model == "polyak" else None
        out = evaluate(self.model, self.val, self.cfg)
        if aligning:
            assert self.val_subset is not None
            some = evaluate(self.model, self.val.take(self.val_subset), self.cfg, references=ref,
                            generator=self.gen, pool=self.val_pool, reference_model=lagged)  # fmt: skip
            out.update({k: v for k, v in some.items() if k not in out})
        out["concept_loss"] = _concept_loss(self.model, self.val)
        out["objective"] = out["mse"]
        if aligning:
            out["objective"] += self.cfg.lambda_align * out["align_loss"]
        out = {f"val_{k}": v for k, v in out.items()}
        out.update({f"overlap_{k}": v for k, v in self.overlap.items()})
        return out

    def save(self, path: Path, identity: dict[str, Any] | None = None) -> None:
        """Weights with their config, spec, history and selected epoch (None while training),
        and `identity` (plain data saying what
        the model is, e.g. its run and the data it was trained on), written atomically.

        Everything but the tensors is plain data, so that `load_model` reads it with
        `weights_only=True`: a model file can never run code on load.
        """
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        plain = json.loads(json.dumps({"config": asdict(self.cfg), "spec": self.spec.pairs,
                                       "model": self.model.settings, "history": self.history,
                                       "selected_epoch": self.selected_epoch,
                                       "identity": identity or {}}, default=float))  # fmt: skip
        torch.save({**plain, "state_dict": self.model.state_dict()}, tmp)
        tmp.replace(path)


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
    reference_model: CCWNet | None = None,
    chunk: int = 4096,
) -> Explanation:
    """Every row's concepts, Da_j and IE_j, the latter matched against (reference, frozen decoder).

    Donors come from `pool` when given, else are drawn now. reference_model (default: model)
    gives the queries' own concept vectors for the estimates, so that they share a concept
    space with the references.
    """
    model.eval()
    s, c, y_hat = _predict(model, data.z)
    reference, decoder = references
    if pool is None:
        pool = draw_pool(reference, data.x, data.treatment, cfg.samples, generator)
    query_med = c if reference_model is None else _mediators(reference_model, data.z)
    ie, phi = _effects_in_chunks(model.spec, decoder, reference.mediators, data, query_med, pool,
                                 cfg, generator)  # fmt: skip
    effects = torch.cat([model.local_effects(s[i : i + chunk]).detach()
                         for i in range(0, len(s), chunk)])  # fmt: skip
    return Explanation(y_hat, model.concept_scores(s, c), c.norm(dim=-1), effects, ie, phi,
                       cosine(effects, ie),
                       model.spec.active_mask(data.treatment) & data.complete[:, None],
                       pool.diagnostics)  # fmt: skip


def evaluate(
    model: CCWNet,
    data: Dataset,
    cfg: TrainConfig,
    references: References | None = None,
    generator: torch.Generator | None = None,
    pool: DonorPool | None = None,
    reference_model: CCWNet | None = None,
) -> dict[str, Any]:
    """MSE, per-pair accuracy and, given (reference, frozen decoder), causal alignment of data.

    Alignment: mean over rows and active concepts of cos(Da_j, IE_j) (see `explain`); also per
    concept, the alignment loss (per row, the sum over active concepts of 1 - cos, averaged),
    phi_mu and the overlap diagnostics.
    """
    model.eval()
    if references is None:
        s, c, y_hat = _predict(model, data.z)
        return _fit_metrics(model.spec, data, y_hat, model.concept_scores(s, c))
    ex = explain(model, data, cfg, references, generator, pool, reference_model)
    out = _fit_metrics(model.spec, data, ex.y_hat, ex.scores)
    out["alignment"] = float(ex.cos[ex.active].mean())
    out["align_loss"] = float(torch.where(ex.active, 1.0 - ex.cos, 0.0).sum(-1).mean())
    for j, name in enumerate(model.spec.names):
        active = ex.active[:, j]
        out[f"cos_{name}"] = float(ex.cos[active, j].mean()) if active.any() else float("nan")
    out["phi_mu"] = float(ex.phi_mu.mean())
    out.update(ex.diagnostics)
    return out


@torch.no_grad()
def _concept_loss(model: CCWNet, data: Dataset) -> float:
    model.eval()
    s, c, _ = _predict(model, data.z)
    return float(model.concept_loss(s, c, data.treatment, data.labelled))


def _fit_metrics(spec: ConceptSpec, data: Dataset, y_hat: torch.Tensor, scores: torch.Tensor):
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
    med = _mediators(model, train.z)
    ref = ReferenceSet.build(train.x, train.treatment, med, cfg.caliper, cfg.tau)
    return References(ref, _frozen_decoder(model))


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
    return evaluate(model, test.to(device), cfg, references=references,
                    generator=torch.Generator(device=device).manual_seed(cfg.seed),
                    pool=pool)  # fmt: skip


def _load(path: Path | str, device: str = "cpu") -> dict[str, Any]:
    """A file saved by Trainer.save: tensors and plain data only (weights_only), or ValueError."""
    try:
        saved = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError:
        raise ValueError(f"{path}: holds objects other than tensors and plain data; refused, "
                         f"since loading them could run code") from None  # fmt: skip
    except Exception as err:  # a damaged file fails in torch's own way
        raise ValueError(f"{path}: not a complete model file ({type(err).__name__})") from None
    if not isinstance(saved, dict):
        raise ValueError(f"{path}: not a CCW-Net model saved by Trainer.save")
    return saved


def read_identity(path: Path | str) -> dict[str, Any]:
    """The identity a model file was saved with (see Trainer.save); {} if none."""
    identity = _load(path).get("identity", {})
    return identity if isinstance(identity, dict) else {}


def load_model(path: Path | str, device: str = "cpu") -> tuple[CCWNet, TrainConfig]:
    """A CCWNet saved by Trainer.save, in eval mode, with its TrainConfig (ValueError if the
    file is damaged, not a model, or holds anything that loading could execute)."""
    saved = _load(path, device)
    try:
        cfg = TrainConfig(**{k: tuple(v) if k == "hidden" else v for k, v in saved["config"].items()})
        settings = {**saved["model"], "hidden": tuple(saved["model"]["hidden"])}
        model = CCWNet(spec=ConceptSpec(pairs=saved["spec"]), **settings)
        model.load_state_dict(saved["state_dict"])
    except (KeyError, TypeError, RuntimeError, ValueError) as err:
        raise ValueError(f"{path}: not a CCW-Net model saved by Trainer.save "
                         f"({type(err).__name__})") from None  # fmt: skip
    return model.to(device).eval(), cfg
