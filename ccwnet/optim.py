"""Each member's own optimisation in a stacked model (members on axis 0 of every weight):
gradients clipped by the member's own norm, and Adam, which is elementwise, so that
torch.optim.Adam over the stacked weights is every member's own Adam."""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = [
    "BETAS",
    "EPS",
    "adam",
    "adam_update_",
    "clip_per_member",
    "count_step",
    "moments",
    "select",
]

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


def adam(params: dict[str, torch.Tensor], lr: float) -> torch.optim.Adam:
    """torch.optim.Adam over the stacked weights, its state made at step 0 (so that a compiled
    step can update its moments from the first step on), with the single-tensor arithmetic
    (foreach=False) on every device."""
    opt = torch.optim.Adam(list(params.values()), lr=lr, betas=BETAS, eps=EPS, foreach=False)
    for p in params.values():
        opt.state[p] = {
            "step": torch.tensor(0.0),
            "exp_avg": torch.zeros_like(p),
            "exp_avg_sq": torch.zeros_like(p),
        }
    return opt


def select(
    opt: torch.optim.Adam, params: dict[str, torch.Tensor], members: torch.Tensor
) -> torch.optim.Adam:
    """An Adam over `params` (the weights of some members of opt's, in its order) holding those
    members' moments (copies) at opt's step count."""
    new = adam(params, opt.param_groups[0]["lr"])
    for old, p in zip(opt.param_groups[0]["params"], params.values(), strict=True):
        state = opt.state[old]
        new.state[p] = {
            "step": state["step"].clone(),
            "exp_avg": state["exp_avg"][members].clone(),
            "exp_avg_sq": state["exp_avg_sq"][members].clone(),
        }
    return new


def moments(opt: torch.optim.Adam) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Adam's first and second moments, in the order of its weights."""
    params = opt.param_groups[0]["params"]
    return [opt.state[p]["exp_avg"] for p in params], [opt.state[p]["exp_avg_sq"] for p in params]


def count_step(opt: torch.optim.Adam) -> tuple[float, float]:
    """Count one step of opt taken outside it (adam_update_); its step size lr / (1 - beta1^t)
    and bias correction sqrt(1 - beta2^t), as torch.optim.Adam computes them."""
    for p in opt.param_groups[0]["params"]:
        opt.state[p]["step"] += 1
    step = float(opt.state[opt.param_groups[0]["params"][0]]["step"])
    beta1, beta2 = BETAS
    return opt.param_groups[0]["lr"] / (1 - beta1**step), (1 - beta2**step) ** 0.5


def adam_update_(
    params: Sequence[torch.Tensor],
    grads: Sequence[torch.Tensor],
    state: tuple[Sequence[torch.Tensor], Sequence[torch.Tensor]],
    step_size: torch.Tensor,
    bias2_sqrt: torch.Tensor,
) -> None:
    """torch.optim.Adam's single-tensor update, in place, for a compiled step: torch.compile
    cannot take torch.optim.Adam into one graph with torch.func.grad's gradients, so the graph
    holds its arithmetic (tested equal to it), step size and bias correction as 0-d inputs."""
    beta1, beta2 = BETAS
    for p, g, exp_avg, exp_avg_sq in zip(params, grads, *state, strict=True):
        exp_avg.lerp_(g, 1.0 - beta1)
        exp_avg_sq.mul_(beta2).addcmul_(g, g, value=1.0 - beta2)
        denom = (exp_avg_sq.sqrt() / bias2_sqrt).add_(EPS)
        p.sub_(step_size * exp_avg / denom)
