"""CCW-Net training cost per member-step against the machine's own arithmetic floor, per head.

The floor: a dense GEMM at the shape of a cohort's first layer (members x batch rows x latent ->
hidden), timed in this process; its rate turns a member-step's FLOPs (trunk forward, its weight
gradients and the hidden layer's input gradient: ~24 MFLOP at batch 256, latent 320) into the
least time the step could take. Each head's cohort step (`ccwnet.Cohort`, 10 members) is timed
plain (imitation + concept loss, the warm-up's and a baseline's step) and causal (every member
with the local effects and the alignment loss), eager and, when the profile compiles its steps
(TrainConfig.compile), compiled (its first epoch, which compiles, untimed), and reported as a
multiple of that floor. Then the eager step split into its parts (forward, local effects,
backward, clipping and Adam, minibatch gather), the causal step with the effects as reverse-mode
products (the formulation before forward mode) over the step as it is, and the per-epoch
estimates per 1,000 training rows: the alignment targets (IE_j through each causal member's
reference model, S = 32) and the validation estimate. One thread throughout.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import torch

from ccwnet import HEADS, Cohort, ConceptSpec, Dataset, TrainConfig
from ccwnet.donors import Donors
from ccwnet.model import EPS, Stack
from ccwnet.optim import clip_per_member
from ccwnet.references import DonorPool
from ccwnet.step import alignment_loss
from pipeline.profiles import get_profile

SPEC = ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive")))


def _timed(step, repeats: int, warmup: int = 3) -> float:
    """Seconds per call of step(), after `warmup` untimed calls."""
    for _ in range(warmup):
        step()
    start = time.perf_counter()
    for _ in range(repeats):
        step()
    return (time.perf_counter() - start) / repeats


def member_step_flops(batch: int, latent: int, hidden: int, out: int) -> float:
    """FLOPs of one member-step's trunk: forward, weight gradients and the hidden layer's input
    gradient (the frozen latent needs none)."""
    forward = 2 * batch * (latent * hidden + hidden * out)
    return 2 * forward + 2 * batch * hidden * out


def gemm_rate(members: int, batch: int, latent: int, hidden: int) -> float:
    """FLOP/s of a dense GEMM at the shape of a cohort's first layer, in this process."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(members * batch, latent, generator=g)
    w = torch.randn(latent, hidden, generator=g)
    out = torch.empty(members * batch, hidden)
    seconds = _timed(lambda: torch.mm(a, w, out=out), 200, warmup=20)
    return 2 * members * batch * latent * hidden / seconds


def _synthetic(n: int, latent: int, seed: int) -> Dataset:
    g = torch.Generator().manual_seed(seed)
    z = torch.tanh(torch.randn(n, latent, generator=g))
    x = torch.randn(n, 8, generator=g)
    t = torch.rand(n, 2, generator=g) < 0.5
    return Dataset(z, x, t, torch.tanh(torch.randn(n, 2, generator=g)))


def _random_donors(train: Dataset, val: Dataset, pool: int) -> Donors:
    """Donors drawn at random (matching costs nothing here: only the estimates are timed)."""
    g = torch.Generator().manual_seed(1)
    order = torch.randperm(len(train), generator=g)
    folds = (order[: len(order) // 2], order[len(order) // 2 :])

    def draws(queries: int, refs: int) -> DonorPool:
        d = lambda: torch.randint(refs, (queries, pool), generator=g)  # noqa: E731
        return DonorPool((d(), d()), (d(), d()), {"dist_min": 0.0})

    return Donors(
        folds,
        (draws(len(folds[0]), len(folds[1])), draws(len(folds[1]), len(folds[0]))),
        draws(len(val), len(folds[0])),
        None,
    )


def cohort_for(head: str, members: int, causal: bool, rows: int, cfg: TrainConfig, latent: int):
    """A cohort of `members` on synthetic rows, past its warm-up, targets random."""
    train, val = _synthetic(rows, latent, 0), _synthetic(max(256, rows // 4), latent, 1)
    scale = dict(get_profile("default").ccwnet.head_logit_scales).get(head, 1.0)
    base = replace(cfg, head=head, logit_scale=scale)
    configs = [replace(base, seed=s, lambda_align=0.05 if causal else 0.0) for s in range(members)]
    cohort = Cohort(SPEC, configs, train, val, donors=_random_donors(train, val, cfg.pool_size))
    cohort._start_alignment()
    if causal:
        g = torch.Generator().manual_seed(2)
        cohort.targets = torch.randn(members, rows, SPEC.num_concepts, 2, generator=g)
    return cohort


def step_seconds(cohort: Cohort, aligning: bool, repeats: int) -> float:
    """Seconds per cohort step, from whole epochs over the cohort's rows (one batch each step)."""
    steps = -(-len(cohort.train) // cohort.cfg.batch_size)
    return _timed(lambda: cohort._epoch(aligning), repeats, warmup=1) / steps


def step_parts(cohort: Cohort, repeats: int) -> dict[str, float]:
    """Seconds per cohort step of each part of an eager causal step, timed apart."""
    cfg, data, M = cohort.cfg, cohort.train, len(cohort)
    idx = torch.stack([torch.randperm(len(data))[: cfg.batch_size] for _ in range(M)])
    rows = {"gather": lambda: (data.z[idx], data.treatment[idx], data.y[idx])}
    stack = cohort.stack
    z, t, y = rows["gather"]()
    params = list(cohort.params.values())

    def forward():
        s = stack.preactivations(z)
        c = stack.normalize(s)
        y_hat = stack.decode(c)
        return s, c, y_hat, (y_hat - y).square().mean((1, 2)) + stack.concept_loss(s, c, t)

    def with_effects():
        s = stack.preactivations(z)
        c = stack.normalize(s)
        y_hat, effects = stack.decode_with_effects(s, c, t)
        loss = (y_hat - y).square().mean((1, 2)) + stack.concept_loss(s, c, t)
        return loss + alignment_loss(effects, *cohort._align_rows(idx, t))

    grads = torch.autograd.grad(with_effects().sum(), params)

    def update():
        clipped = [g.clone() for g in grads]
        clip_per_member(clipped, cfg.grad_clip)
        cohort.optimizer.step(params, clipped)

    out = {name: _timed(fn, repeats) for name, fn in rows.items()}
    out["forward"] = _timed(forward, repeats)
    out["local effects + alignment loss"] = _timed(with_effects, repeats) - out["forward"]
    out["backward"] = (
        _timed(lambda: torch.autograd.grad(with_effects().sum(), params), repeats)
        - out["forward"]
        - out["local effects + alignment loss"]
    )
    out["clipping + Adam"] = _timed(update, repeats)
    return out


def reverse_mode_effects(
    stack: Stack, s: torch.Tensor, c: torch.Tensor | None = None, treatment=None
):
    """The action and local effects as A vector-Jacobian products through autograd with
    create_graph (so that training takes a double backward): the formulation before forward
    mode, kept here as the baseline of the same step. Every concept's effects, whatever the
    treatment (the alignment loss masks the inactive ones)."""
    c = stack.normalize(s) if c is None else c
    y = stack.decode(c)
    u = s / (s.norm(dim=-1, keepdim=True) + EPS)
    grads = [
        torch.autograd.grad(y[..., a].sum(), s, create_graph=True)[0] for a in range(y.shape[-1])
    ]
    return y, torch.stack([(g * u).sum(-1) for g in grads], dim=-1)


def forward_mode_gain(cohort: Cohort, repeats: int) -> float:
    """Causal step time with reverse-mode effects over that with forward mode, interleaved."""
    forward_mode = Stack.decode_with_effects
    times: dict[bool, list[float]] = {True: [], False: []}
    try:
        for _ in range(repeats):
            for reverse in (True, False):
                Stack.decode_with_effects = reverse_mode_effects if reverse else forward_mode
                times[reverse].append(_timed(lambda: cohort._epoch(True), 1, warmup=0))
    finally:
        Stack.decode_with_effects = forward_mode
    return min(times[True]) / min(times[False])


def estimate_seconds(cohort: Cohort) -> tuple[float, float]:
    """Seconds per 1,000 training rows of the targets, and per 1,000 validation rows of the
    validation estimate (its fit metrics included)."""
    feats = [cohort._features(cohort.reference, cohort.train.z, r) for r in cohort.donors.folds]
    targets = _timed(lambda: cohort._compute_targets(feats), 1, warmup=1)
    validation = _timed(lambda: cohort._validate(feats), 1, warmup=1)
    return 1000 * targets / len(cohort.train), 1000 * validation / len(cohort.val)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=10)
    parser.add_argument("--rows", type=int, default=8192, help="training rows per timed epoch")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--profile", default="paper", help="whose ccwnet settings and latent width")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    profile = get_profile(args.profile)
    cfg, latent, M = profile.ccwnet.train, profile.latent_width, args.members
    hidden, out = cfg.hidden[0], SPEC.num_concepts * cfg.concept_dim
    flops = member_step_flops(cfg.batch_size, latent, hidden, out)
    rate = gemm_rate(M, cfg.batch_size, latent, hidden)
    floor = flops / rate
    print(
        f"ccwnet bench ({args.profile} settings): batch {cfg.batch_size}, latent {latent}, "
        f"{M} members, one thread"
    )
    print(
        f"  floor: GEMM {rate / 1e9:.1f} GFLOP/s at ({M * cfg.batch_size} x {latent}) @ "
        f"({latent} x {hidden}); {flops / 1e6:.1f} MFLOP per member-step -> "
        f"{floor * 1e3:.3f} ms"
    )
    eager = replace(cfg, compile=False)
    kinds = [("eager", eager)] + ([("compiled", cfg)] if cfg.compile else [])
    print(
        f"  {'head':9s} {'steps':9s} {'plain ms':>9s} {'x floor':>8s} {'causal ms':>10s} {'x floor':>8s}   "
        f"targets s/1k rows  validation s/1k rows"
    )
    for head in HEADS:
        for kind, kcfg in kinds:
            plain = (
                step_seconds(
                    cohort_for(head, M, False, args.rows, kcfg, latent), False, args.repeats
                )
                / M
            )
            causal_cohort = cohort_for(head, M, True, args.rows, kcfg, latent)
            causal = step_seconds(causal_cohort, True, args.repeats) / M
            estimates = ""
            if kind == "eager":  # the estimates never train: the same either way
                targets, validation = estimate_seconds(causal_cohort)
                estimates = f"{targets:17.3f}  {validation:20.3f}"
            print(
                f"  {head:9s} {kind:9s} {plain * 1e3:9.3f} {plain / floor:8.1f} {causal * 1e3:10.3f} "
                f"{causal / floor:8.1f}   {estimates}"
            )
    print(
        "  eager causal step with reverse-mode effects (double backward) / with forward mode, same run:"
    )
    for head in HEADS:
        gain = forward_mode_gain(
            cohort_for(head, M, True, args.rows, eager, latent), args.repeats + 1
        )
        print(f"  {head:9s} x{gain:.2f}")
    print("  eager causal step by part, ms per member-step:")
    for head in HEADS:
        parts = step_parts(cohort_for(head, M, True, args.rows, eager, latent), 20)
        print(f"  {head:9s} " + ", ".join(f"{k} {v / M * 1e3:.3f}" for k, v in parts.items()))


if __name__ == "__main__":
    main()
