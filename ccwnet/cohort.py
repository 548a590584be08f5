"""Training CCW-Net: imitation + concept supervision, then causal alignment (appendix D, E.6),
for a cohort of members of one architecture at once.

Alignment is off for the warm-up epochs. When it starts, each member takes a lagged copy of
itself (its reference model); the complete training rows are split into two folds (shared
donors, see ccwnet.donors), and a fold's queries are matched only against the other fold
(cross-fitting). Every aligning epoch moves each reference model a share of the way to its
member (Polyak), re-reads the reference rows' and queries' concept vectors through it and
re-estimates the targets IE of every training row through its decoder. Validation alignment
goes through each member's own current weights, as the held-out estimates go through the
trained model's, for either regime (baseline members, lambda_align = 0, read no targets).

A cohort is one stacked model (`ccwnet.Stack`): every step is one batched pass and one Adam step
for all members, while each member keeps its own minibatch order (shared by the members of one
seed), gradient clipping by its own norm, reference model, targets, validation, best epoch,
checkpoints and history. A step is ccwnet.step's (eager, or with TrainConfig.compile one
compiled graph of loss, gradients, clipping and Adam's update); its optimiser and clipping are
ccwnet.optim's. Members never mix, so a member's result does not depend on which others share
its cohort (up to the rounding of batched matrix products): a single run is a cohort of one.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, NamedTuple

import torch

from ccwnet import optim
from ccwnet.clock import Clock
from ccwnet.config import TrainConfig, checkpoint_name
from ccwnet.dataset import Dataset
from ccwnet.donors import Donors, build_donors
from ccwnet.explain import cosine, fit_metrics
from ccwnet.files import save_model
from ccwnet.mediation import effects_from_features, indirect_from_features
from ccwnet.model import CCWNet, Stack
from ccwnet.spec import ConceptSpec
from ccwnet.step import Batch, compile_step, gather, groups, train_step
from ccwnet.wrapper import Wrapper

__all__ = ["Best", "Cohort"]

_PER_MEMBER = ("seed", "lambda_align")
"""The settings members of one cohort may differ in; every other one they share."""
_DRAW_STREAM = 0x5EED
"""Offset from a member's seed to that of its Monte Carlo draws (its shuffles use the seed)."""
_VAL_SUBSET_SEED = 0
"""Seed of the validation subset (TrainConfig.val_rows), the same for every member."""
_HYBRID_BYTES = 2 << 20
"""Bytes of hybrid features per pass of the estimates (see Cohort._hybrid_chunk): passes of
about an L2 cache's size keep the capsule head's routing in cache (docs/results.md)."""


class Best(NamedTuple):
    """A member's best aligning epoch so far."""

    objective: float
    """Its validation objective (imitation MSE + lambda_align x alignment loss)."""
    epoch: int
    """The epoch."""
    weights: dict[str, torch.Tensor]
    """The member's weights after it."""


def _shared(configs: Sequence[TrainConfig]) -> TrainConfig:
    """The settings every member shares; ValueError naming the first that differs."""
    if not configs:
        raise ValueError("a cohort needs at least one member")
    base = replace(configs[0], seed=0, lambda_align=0.0)
    for cfg in configs[1:]:
        other = replace(cfg, seed=0, lambda_align=0.0)
        if other != base:
            field = next(k for k, v in asdict(base).items() if asdict(other)[k] != v)
            mine, theirs = asdict(base)[field], asdict(other)[field]
            raise ValueError(
                f"members of one cohort may differ only in {_PER_MEMBER}; "
                f"{field} differs ({mine!r} vs {theirs!r})"
            )
    return configs[0]


def _generator(device: str, seed: int) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(seed)


def _copy_generator(gen: torch.Generator) -> torch.Generator:
    new = torch.Generator(device=gen.device)
    new.set_state(gen.get_state())
    return new


class Cohort:
    """Members of one architecture (TrainConfigs differing only in seed and lambda_align),
    trained on one training split as one stacked model, each validated on `val` every epoch.

    Args:
        spec: the concept pairs.
        configs: one TrainConfig per member; they may differ only in seed and lambda_align.
        train: the training split (its latent's dtype is the weights').
        val: the validation split, scored every epoch.
        donors: the folds and donor pools to align with, shared by the runs on one dataset
            (see ccwnet.donors); None: matched here with seed 0 when alignment starts.
        checkpoint_dirs: per member, where its checkpoints go (None: none).
        progress: progress(epoch, rows), called after every epoch with each member's row of
            history.

    Raises:
        ValueError: no member, members that differ in a shared setting, or a checkpoint
            folder list of another length.
    """

    def __init__(
        self,
        spec: ConceptSpec,
        configs: Sequence[TrainConfig],
        train: Dataset,
        val: Dataset,
        donors: Donors | None = None,
        checkpoint_dirs: Sequence[Path | None] | None = None,
        progress: Callable[[int, list[dict[str, Any]]], None] | None = None,
    ) -> None:
        self.cfg = _shared(configs)
        self.configs = list(configs)
        cfg, device = self.cfg, self.cfg.device
        self.spec = spec
        self.train, self.val = train.to(device), val.to(device)
        models = [
            CCWNet(
                train.z.shape[1],
                spec,
                cfg.head,
                cfg.concept_dim,
                train.y.shape[1],
                cfg.hidden,
                cfg.capsules,
                cfg.routing_iters,
                generator=torch.Generator().manual_seed(c.seed),
                logit_scale=cfg.logit_scale,
            )
            for c in configs
        ]
        self.settings = models[0].settings
        states = [m.state_dict() for m in models]
        # The weights take the latent's dtype: float64 data train a float64 cohort.
        params = {
            k: torch.stack([s[k] for s in states]).to(device, train.z.dtype) for k in states[0]
        }
        self._set_params(params)
        seeds = sorted({c.seed for c in configs})
        self.streams = [_generator(device, s) for s in seeds]
        """One minibatch-order generator per seed: a seed's members read the same order."""
        self.stream_of = [seeds.index(c.seed) for c in configs]
        self.draws = [_generator(device, c.seed + _DRAW_STREAM) for c in configs]
        """Each member's Monte Carlo draws (donors picked from its pools)."""
        self.donors = donors
        self.checkpoint_dirs = list(checkpoint_dirs or [None] * len(configs))
        if len(self.checkpoint_dirs) != len(configs):
            raise ValueError("checkpoint_dirs must name one folder (or None) per member")
        self.progress = progress
        self.histories: list[list[dict[str, Any]]] = [[] for _ in configs]
        self.best: list[Best | None] = [None] * len(configs)
        """Per member, its best aligning epoch so far."""
        self.selected_epochs: list[int | None] = [None] * len(configs)
        """Per member, the epoch whose weights it holds once training is done."""
        self.reference: Stack | None = None
        """The members' reference models (lagged copies), once alignment has started."""
        self.targets: torch.Tensor | None = None
        """(C, N, J, A) IE_j of every training row for the C causal members (in member order)."""
        self.overlap: dict[str, float] = {}
        self.val_subset: torch.Tensor | None = None
        self._compiled: dict[tuple[int, ...], Callable[..., tuple[torch.Tensor, ...]]] = {}
        """The compiled step losses (TrainConfig.compile), by aligning members."""

    def _set_params(
        self,
        params: dict[str, torch.Tensor],
        members: torch.Tensor | None = None,
        source: optim.Adam | None = None,
    ) -> None:
        """The members' weights (copies, leaves of autograd) and their Adam: fresh, or the
        moments of `members` of the optimizer `source`."""
        self.params = {k: v.detach().clone().requires_grad_(True) for k, v in params.items()}
        fresh = source is None
        self.optimizer = (
            optim.Adam(self.params, self.cfg.learning_rate) if fresh else source.select(members)
        )

    def __len__(self) -> int:
        return len(self.configs)

    @property
    def stack(self) -> Stack:
        """The members' passes over their current (trainable) weights."""
        return Stack(self.spec, self.settings, self.params)

    @property
    def epochs_done(self) -> int:
        return len(self.histories[0])

    @property
    def causal(self) -> list[int]:
        """The members that train with the alignment loss (lambda_align > 0)."""
        return [m for m, c in enumerate(self.configs) if c.lambda_align > 0.0]

    def model(self, m: int) -> CCWNet:
        """Member m as a CCWNet holding a copy of its current weights."""
        net = CCWNet(spec=self.spec, **self.settings).to(self.cfg.device, self.train.z.dtype)
        with torch.no_grad():
            net.load_state_dict({k: v[m].detach().clone() for k, v in self.params.items()})
        return net.eval()

    def wrapper(self, m: int) -> Wrapper:
        """Member m, trained, as a fitted Wrapper against the cohort's training rows.

        Args:
            m: the member, in the order of the configs.

        Returns:
            A Wrapper holding a copy of the member's weights: training on changes it no more.
        """
        return Wrapper.of(self.model(m), self.configs[m], self.train)

    # -------------------------------------------------------------- forking
    def fork(
        self,
        configs: Sequence[TrainConfig],
        sources: Sequence[int],
        checkpoint_dirs: Sequence[Path | None] | None = None,
    ) -> Cohort:
        """A cohort whose member i goes on from member sources[i] of this one (weights, Adam
        moments, minibatch order, draws, history) with configs[i] (its lambda_align may
        differ, and whether its steps are compiled). Before alignment, training never reads
        lambda_align, so one warm-up serves both regimes: what each member would have given
        from scratch, at its warm-up's cost."""
        if self.reference is not None:
            raise ValueError("alignment has started: the state is no longer a warm-up's")
        if len(configs) != len(sources):
            raise ValueError("fork needs one source member per config")
        for cfg, m in zip(configs, sources, strict=True):
            if cfg.seed != self.configs[m].seed:
                raise ValueError(f"member {m} has seed {self.configs[m].seed}, not {cfg.seed}")
        new = copy.copy(self)
        new.cfg, new.configs = _shared(configs), list(configs)
        # compile changes how a step runs, never what it computes (to rounding)
        if replace(new.cfg, seed=0, lambda_align=0.0, compile=False) != replace(
            self.cfg, seed=0, lambda_align=0.0, compile=False
        ):
            raise ValueError("a fork changes only seed, lambda_align and compile")
        idx = torch.as_tensor(list(sources), device=self.cfg.device)
        new._set_params({k: v[idx] for k, v in self.params.items()}, idx, self.optimizer)
        copies = {
            s: _copy_generator(self.streams[s])
            for s in sorted({self.stream_of[m] for m in sources})
        }
        order = sorted(copies)
        new.streams = [copies[s] for s in order]
        new.stream_of = [order.index(self.stream_of[m]) for m in sources]
        new.draws = [_copy_generator(self.draws[m]) for m in sources]
        new.histories = [copy.deepcopy(self.histories[m]) for m in sources]
        new.best, new.selected_epochs = [None] * len(configs), [None] * len(configs)
        new.checkpoint_dirs = list(checkpoint_dirs or [None] * len(configs))
        return new

    # ----------------------------------------------------------- references
    def _start_alignment(self) -> None:
        cfg = self.cfg
        if self.donors is None:
            self.donors = build_donors(
                self.train, self.val, None, cfg.caliper, cfg.tau, cfg.pool_size, seed=0
            )
        if len(self.donors.val.single[0]) != len(self.val):
            raise ValueError(
                f"donors were matched for {len(self.donors.val.single[0])} "
                f"validation rows, not {len(self.val)}"
            )
        self.reference = self.stack.detached()
        folds = self.donors.folds
        self.overlap = _pooled(
            [(len(r), p.diagnostics) for r, p in zip(folds, self.donors.train, strict=True)]
        )
        n_val = len(self.val)
        if 0 < cfg.val_rows < n_val:
            gen = _generator(cfg.device, _VAL_SUBSET_SEED)
            pick = torch.randperm(n_val, generator=gen, device=cfg.device)[: cfg.val_rows]
            self.val_subset = pick.sort().values
        else:
            self.val_subset = torch.arange(n_val, device=cfg.device)

    def _refresh(self) -> None:
        """Polyak: each reference model moves refresh_fraction of the way to its member."""
        assert self.reference is not None
        with torch.no_grad():
            for k, lag in self.reference.w.items():
                lag.lerp_(self.params[k], self.cfg.refresh_fraction)

    def _features(
        self, stack: Stack, z: torch.Tensor, rows: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The block features of rows z (N, latent), or of z[rows], through every member of
        stack, (M, N, J, F); rows are gathered a chunk at a time (no copy of z)."""
        step, n = self.cfg.chunk_rows, len(z) if rows is None else len(rows)
        parts = []
        with torch.no_grad():
            for i in range(0, n, step):
                chunk = z[i : i + step] if rows is None else gather(z, rows[i : i + step])
                parts.append(stack.features(stack.normalize(stack.preactivations(chunk))))
        return torch.cat(parts, dim=1)

    def _fold_features(self) -> list[torch.Tensor]:
        """The causal members' reference models' block features of each fold's rows (what
        their targets read), in `causal` order."""
        assert self.reference is not None and self.donors is not None
        reference = self.reference.select(torch.as_tensor(self.causal, device=self.cfg.device))
        return [self._features(reference, self.train.z, rows) for rows in self.donors.folds]

    def _compute_targets(self, fold_features: list[torch.Tensor]) -> torch.Tensor:
        """IE of every training row for the causal members, each fold's rows matched against
        the other fold, through each member's reference model."""
        assert self.reference is not None and self.donors is not None
        causal = self.causal
        reference = self.reference.select(torch.as_tensor(causal, device=self.cfg.device))
        J, A = self.spec.num_concepts, self.train.y.shape[1]
        ie = self.train.z.new_zeros(len(causal), len(self.train), J, A)
        draws = [self.draws[m] for m in causal]
        step = self._hybrid_chunk(len(causal), fold_features[0])
        for k, rows in enumerate(self.donors.folds):
            feats, other, pool = fold_features[k], fold_features[1 - k], self.donors.train[k]
            for i in range(0, len(rows), step):
                sl = slice(i, i + step)
                ie[:, rows[sl]] = indirect_from_features(
                    self.spec,
                    reference.combine,
                    other,
                    self.train.treatment[rows[sl]],
                    feats[:, sl],
                    pool.take(sl),
                    self.cfg.samples,
                    draws,
                )
        return ie

    def _hybrid_chunk(self, members: int, features: torch.Tensor) -> int:
        """Queries per pass of the estimates: TrainConfig.chunk_rows where the hybrids are never
        written out (Stack.compiled_hybrids), else as many as keep their features (members x
        queries x S x J x F) near _HYBRID_BYTES, so that each pass over them stays in cache."""
        if Stack.compiled_hybrids(features.device):
            return self.cfg.chunk_rows
        per_query = members * self.cfg.samples * features[0, 0].numel() * features.element_size()
        return max(1, _HYBRID_BYTES // per_query)

    # --------------------------------------------------------------- epochs
    def fit(self, until: int | None = None) -> list[list[dict[str, Any]]]:
        """Train on from the epochs done so far.

        Args:
            until: the epoch to stop before (default: the configs' epochs, then each member
                ends on the epoch its TrainConfig.keep names).

        Returns:
            Every member's history, one dict per epoch (data/README.md's history columns).
        """
        cfg = self.cfg
        for epoch in range(self.epochs_done, cfg.epochs if until is None else until):
            clock = Clock()
            aligning = epoch >= cfg.warmup_epochs
            if aligning:
                if self.reference is None:
                    self._start_alignment()
                else:
                    self._refresh()
                fold_features = self._fold_features() if self.causal else None
                clock.lap("references")
                if fold_features is not None:
                    self.targets = self._compute_targets(fold_features)
                    del fold_features  # the validation's features take their place
                clock.lap("targets")
            train_mse, train_align = self._epoch(aligning)
            clock.lap("steps")
            rows = self._validate(aligning, self._estimating(epoch) if aligning else None)
            clock.lap("validation")
            for m, row in enumerate(rows):
                row = {
                    "epoch": epoch,
                    "aligning": aligning,
                    "train_mse": float(train_mse[m]),
                    "train_align_loss": float(train_align[m]),
                    **row,
                    **clock.seconds(),
                }
                self.histories[m].append(row)
                if aligning:
                    self._track_best(m, row)
            if self.progress is not None:
                self.progress(epoch, [h[-1] for h in self.histories])
            last = epoch + 1 == cfg.epochs
            if cfg.saves_checkpoint(epoch + 1):
                for m, folder in enumerate(self.checkpoint_dirs):
                    if folder is not None:
                        self.save(m, folder / checkpoint_name(epoch + 1))
            if last:
                self._select()
        return self.histories

    def _track_best(self, m: int, row: dict[str, Any]) -> None:
        best = self.best[m]
        if best is None or row["val_objective"] < best.objective:
            weights = {k: v[m].detach().clone() for k, v in self.params.items()}
            self.best[m] = Best(row["val_objective"], row["epoch"], weights)

    def _estimating(self, epoch: int) -> list[int]:
        """The members whose validation alignment an aligning epoch estimates: the causal ones,
        and the others every cfg.baseline_alignment_every epochs and on the last."""
        cfg = self.cfg
        due = (
            epoch + 1 - cfg.warmup_epochs
        ) % cfg.baseline_alignment_every == 0 or epoch + 1 == cfg.epochs
        return [m for m, c in enumerate(self.configs) if due or c.lambda_align > 0.0]

    def _select(self) -> None:
        """End each member on the epoch cfg.keep names (the final checkpoints keep the last),
        and estimate the kept epoch's validation alignment where that epoch skipped it."""
        for m in range(len(self)):
            best = self.best[m]
            if self.cfg.keep == "best" and best is not None:
                with torch.no_grad():
                    for k, v in self.params.items():
                        v[m] = best.weights[k]
                self.selected_epochs[m] = best.epoch
            else:
                self.selected_epochs[m] = self.epochs_done - 1
        kept = [self.histories[m][self.selected_epochs[m]] for m in range(len(self))]
        missing = [
            m for m, row in enumerate(kept) if row["aligning"] and "val_alignment" not in row
        ]
        if missing:
            rows = self._validate(True, missing)
            for m in missing:
                kept[m].update({k: v for k, v in rows[m].items() if k not in kept[m]})

    def _epoch(self, aligning: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """One pass over the training rows, every member on its own order; (M,) mean MSE and
        alignment loss (NaN where not in the loss)."""
        cfg, data, M = self.cfg, self.train, len(self)
        n = len(data)
        orders = torch.stack(
            [torch.randperm(n, generator=g, device=cfg.device) for g in self.streams]
        )
        stream_of = torch.as_tensor(self.stream_of, device=cfg.device)
        own = self.stream_of == list(range(M))  # every member a seed of its own: no copies

        def per_member(table: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
            gathered = gather(table, rows)
            return gathered if own else gathered.index_select(0, stream_of)

        causal = self.causal if aligning else []
        at_causal = torch.as_tensor(causal, dtype=torch.long, device=cfg.device)
        lam = data.z.new_tensor([c.lambda_align for c in self.configs])
        mse_sum, align_sum = data.z.new_zeros(M), data.z.new_zeros(M)
        compiled = self._compiled_fn(causal)
        settings = {
            "spec": self.spec,
            "settings": self.settings,
            "groups": groups(M, causal, cfg.device),
            "lambda_cls": cfg.lambda_cls,
            "max_norm": cfg.grad_clip,
        }
        state = (self.optimizer.exp_avg, self.optimizer.exp_avg_sq)
        for i in range(0, n, cfg.batch_size):
            # A seed's members read the same rows: each stream's are gathered from the (large)
            # tables once, then copied per member from the (cached) gathered ones.
            rows = orders[:, i : i + cfg.batch_size]
            width = rows.shape[1]
            z, t, y = (per_member(tab, rows) for tab in (data.z, data.treatment, data.y))
            labelled = None if data.labelled is None else per_member(data.labelled, rows)
            ie = on = None
            if causal:
                ie, on = self._align_rows(rows.index_select(0, stream_of[at_causal]), t[at_causal])
            batch = Batch(z, t, y, labelled, ie, on)
            # The compiled step has the full batch's shapes; the epoch's last, shorter, runs eagerly.
            if compiled is not None and width == cfg.batch_size:
                step_size, bias2_sqrt = map(data.z.new_tensor, self.optimizer.count_step())
                imitation, align = compiled(
                    self.params, state, batch, lam, step_size, bias2_sqrt, **settings
                )
            else:
                imitation, align = train_step(self.params, self.optimizer, batch, lam, **settings)
            if causal:
                align_sum += align * width
            mse_sum += imitation * width
        align = torch.full_like(mse_sum, float("nan"))
        if causal:
            align[causal] = align_sum[causal] / n
        return mse_sum / n, align

    def _align_rows(
        self, rows: torch.Tensor, treatment: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The causal members' targets IE (C, B, J, A) at their rows (C, B), and where the
        alignment loss reads them (C, B, J): each pair's active concept (of treatment, the
        rows' (C, B, P)), on complete rows."""
        assert self.targets is not None  # its rows are the causal members, in member order
        C, N = self.targets.shape[:2]
        offsets = torch.arange(C, device=rows.device)[:, None] * N
        ie = gather(self.targets.view(C * N, *self.targets.shape[2:]), rows + offsets)
        complete = gather(self.train.complete, rows)
        mask = self.spec.active_mask(treatment.reshape(-1, treatment.shape[-1])).view(
            *rows.shape, -1
        )
        return ie, (mask & complete[..., None]).to(ie.dtype)

    def _compiled_fn(
        self, causal: list[int]
    ) -> Callable[..., tuple[torch.Tensor, torch.Tensor]] | None:
        """The compiled step, once per set of aligning members (which fixes the grouping), when
        TrainConfig.compile asks; else None (every step is ccwnet.step.train_step)."""
        if not self.cfg.compile:
            return None
        key = tuple(causal)
        if key not in self._compiled:
            self._compiled[key] = compile_step()
        return self._compiled[key]

    # ----------------------------------------------------------- validation
    def _validate(
        self, aligning: bool, estimating: list[int] | None = None
    ) -> list[dict[str, Any]]:
        """Each member's validation row: fit metrics and concept loss on every row; when aligning,
        alignment on the validation subset against fold 0, through the member's own current
        weights (see _validate_alignment), of the members `estimating` names (None: all)."""
        cfg, val, M = self.cfg, self.val, len(self)
        stack = self.stack
        with torch.no_grad():
            outs = [
                stack(val.z[i : i + cfg.chunk_rows]) for i in range(0, len(val), cfg.chunk_rows)
            ]
            s, c, y_hat = (torch.cat(parts, dim=1) for parts in zip(*outs, strict=True))
            t = val.treatment.expand(M, *val.treatment.shape)
            labelled = None if val.labelled is None else val.labelled.expand(M, *val.labelled.shape)
            concept_loss = stack.concept_loss(s, c, t, labelled)
            scores = stack.concept_scores(s, c)
        rows = [fit_metrics(self.spec, val, y_hat[m], scores[m]) for m in range(M)]
        for m, row in enumerate(rows):
            row["concept_loss"] = float(concept_loss[m])
            row["objective"] = row["mse"]
        members = list(range(M)) if estimating is None else estimating
        if aligning and members:
            for m, extra in zip(members, self._validate_alignment(s, c, members), strict=True):
                rows[m].update(extra)
                rows[m]["objective"] += self.configs[m].lambda_align * extra["align_loss"]
        out = []
        for row in rows:
            row = {f"val_{k}": v for k, v in row.items()}
            row.update({f"overlap_{k}": v for k, v in self.overlap.items()})
            out.append(row)
        return out

    def _validate_alignment(
        self, s: torch.Tensor, c: torch.Tensor, members: list[int]
    ) -> list[dict[str, Any]]:
        """For each of `members`: mean active cos(Da_j, IE_j) of the validation subset, the
        alignment loss, cos per concept, phi_mu and the validation pool's overlap diagnostics;
        s and c are every member's concept scores and vectors of the validation rows.

        IE_j goes through the member's current weights (decoder, and concept vectors of the
        queries and of fold 0's reference rows), as the held-out estimates go through the
        trained model's (ccwnet.explain.final_references): the epoch kept is then the one whose
        explanations agree with themselves. Through the reference model instead, a member
        still catching up with a moving target scored high against that target: the paper
        profile's attention head kept epochs 60-70 of 100 on validation alignment 0.88-0.91,
        whose own (test) alignment was 0.53-0.76, and 0.85-0.91 by epoch 100."""
        assert self.donors is not None and self.val_subset is not None
        cfg, spec, val, M = self.cfg, self.spec, self.val, len(members)
        subset, stack, draws = self.val_subset, self.stack, [self.draws[m] for m in members]
        if len(self) > M:
            idx = torch.as_tensor(members, device=cfg.device)
            stack, s, c = stack.select(idx), s[idx], c[idx]
        donor_features = self._features(stack, self.train.z, self.donors.folds[0])
        pool = self.donors.val.take(subset)
        step = self._hybrid_chunk(M, donor_features)
        J = spec.num_concepts
        active = spec.active_mask(val.treatment[subset]) & val.complete[subset, None]  # (n, J)
        cos_sum = torch.zeros(M, J, dtype=torch.float64, device=cfg.device)
        loss_sum = torch.zeros(M, dtype=torch.float64, device=cfg.device)
        phi_sum = torch.zeros(M, dtype=torch.float64, device=cfg.device)
        for i in range(0, len(subset), step):
            rows = subset[i : i + step]
            with torch.no_grad():
                effects = stack.local_effects(s[:, rows], val.treatment[rows].expand(M, -1, -1))
                queries = stack.features(c[:, rows])
                eff = effects_from_features(
                    spec,
                    stack.combine,
                    donor_features,
                    val.treatment[rows],
                    queries,
                    pool.take(slice(i, i + step)),
                    cfg.samples,
                    draws,
                )
            cos = cosine(effects, eff.ie).double()  # (M, n, J)
            on = active[i : i + step].double()
            cos_sum += (cos * on).sum(1)
            loss_sum += ((1.0 - cos) * on).sum((1, 2))
            phi_sum += eff.phi_mu.double().sum(1)
        counts = active.sum(0).double()  # (J,)
        out = []
        for m in range(M):
            row = {
                "alignment": float(cos_sum[m].sum() / counts.sum()),
                "align_loss": float(loss_sum[m] / len(subset)),
            }
            for j, name in enumerate(spec.names):
                row[f"cos_{name}"] = (
                    float(cos_sum[m, j] / counts[j]) if counts[j] > 0 else float("nan")
                )
            row["phi_mu"] = float(phi_sum[m] / len(subset))
            row.update(pool.diagnostics)
            out.append(row)
        return out

    # ---------------------------------------------------------------- files
    def save(self, m: int, path: Path, identity: dict[str, Any] | None = None) -> None:
        """Member m's current weights with its config, spec, history and selected epoch (None
        while training), and `identity`, written atomically (see ccwnet.files)."""
        save_model(
            path,
            self.model(m),
            self.configs[m],
            self.histories[m],
            self.selected_epochs[m],
            identity,
        )


def _pooled(diagnostics: list[tuple[int, dict[str, float]]]) -> dict[str, float]:
    """Overlap diagnostics of several query sets (their sizes, theirs) as one set's."""
    total = sum(m for m, _ in diagnostics)
    pooled = {key: sum(m * d[key] for m, d in diagnostics) / total for key in diagnostics[0][1]}
    pooled["dist_min"] = min(d["dist_min"] for _, d in diagnostics)
    return pooled
