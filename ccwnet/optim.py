"""Each member's own optimisation in a stacked model (members on axis 0 of every weight):
gradients clipped by the member's own norm, and Adam, which is elementwise, so that Adam over
the stacked weights is every member's own Adam."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch.optim.adam import adam

__all__ = ["BETAS", "EPS", "Adam", "adam_update_", "clip_per_member"]

BETAS = (0.9, 0.999)
"""Adam's moment decays (torch.optim.Adam's defaults)."""
EPS = 1e-8
"""Adam's denominator guard (torch.optim.Adam's default)."""


def clip_per_member(grads: Sequence[torch.Tensor], max_norm: float) -> torch.Tensor:
    """Scale each member's gradients (axis 0 of every tensor) to norm <= max_norm, in place, as
    torch.nn.utils.clip_grad_norm_ would for that member alone; returns the norms before, (M,)."""
    norms = torch.stack([g.flatten(1).square().sum(1) for g in grads]).sum(0).sqrt()
    coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(coef.view(-1, *([1] * (g.dim() - 1))))
    return norms


class Adam:
    """Adam over stacked weights: its moments (members on axis 0, as the weights) and step
    counts, updated by torch.optim.adam.adam, the function torch.optim.Adam.step runs (its
    single-tensor arithmetic on every device), called without the optimizer class, whose
    per-step hooks and first-use import of torch._dynamo cost more than a small model's step."""

    def __init__(self, params: dict[str, torch.Tensor], lr: float) -> None:
        self.lr = lr
        self.exp_avg = [torch.zeros_like(p) for p in params.values()]
        self.exp_avg_sq = [torch.zeros_like(p) for p in params.values()]
        self.steps = [torch.tensor(0.0) for _ in params]
        """Steps taken, one 0-d tensor per weight (as torch.optim.Adam keeps them)."""

    @torch.no_grad()
    def step(self, params: Sequence[torch.Tensor], grads: Sequence[torch.Tensor]) -> None:
        """torch.optim.Adam's update of every weight by its gradient, in place."""
        adam(
            list(params),
            list(grads),
            self.exp_avg,
            self.exp_avg_sq,
            [],
            self.steps,
            foreach=False,
            capturable=False,
            differentiable=False,
            fused=None,
            grad_scale=None,
            found_inf=None,
            has_complex=False,
            amsgrad=False,
            beta1=BETAS[0],
            beta2=BETAS[1],
            lr=self.lr,
            weight_decay=0.0,
            eps=EPS,
            maximize=False,
        )

    def select(self, members: torch.Tensor) -> Adam:
        """The moments of some members (copies), at the same step counts."""
        new = Adam({}, self.lr)
        new.exp_avg = [v[members].clone() for v in self.exp_avg]
        new.exp_avg_sq = [v[members].clone() for v in self.exp_avg_sq]
        new.steps = [s.clone() for s in self.steps]
        return new

    def count_step(self) -> tuple[float, float]:
        """Count one step taken outside `step` (adam_update_); its step size lr / (1 - beta1^t)
        and bias correction sqrt(1 - beta2^t), as torch.optim.Adam computes them."""
        for s in self.steps:
            s += 1
        t = float(self.steps[0])
        beta1, beta2 = BETAS
        return self.lr / (1 - beta1**t), (1 - beta2**t) ** 0.5


def adam_update_(
    params: Sequence[torch.Tensor],
    grads: Sequence[torch.Tensor],
    state: tuple[Sequence[torch.Tensor], Sequence[torch.Tensor]],
    step_size: torch.Tensor,
    bias2_sqrt: torch.Tensor,
) -> None:
    """torch.optim.Adam's single-tensor update, in place, for a compiled step: torch.compile
    cannot take the optimizer into one graph with torch.func.grad's gradients, so the graph
    holds its arithmetic (tested equal to it), step size and bias correction as 0-d inputs."""
    beta1, beta2 = BETAS
    for p, g, exp_avg, exp_avg_sq in zip(params, grads, *state, strict=True):
        exp_avg.lerp_(g, 1.0 - beta1)
        exp_avg_sq.mul_(beta2).addcmul_(g, g, value=1.0 - beta2)
        denom = (exp_avg_sq.sqrt() / bias2_sqrt).add_(EPS)
        p.sub_(step_size * exp_avg / denom)
