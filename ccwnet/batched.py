"""Several CCW-Net members of one architecture trained as one batched model (`torch.func`).

A head's seeds and regimes are the same small network with other weights. `Members` stacks their
parameters (`torch.func.stack_module_state`) and runs every member's forward pass and loss under
`torch.func.vmap`, so that a step is a few large matrix products instead of many small ones.
Each member sees its own minibatch; the members' losses are summed before the backward pass, so
each member's gradient is its own, and Adam, being elementwise, updates each member as its own
optimizer would. A member's result does not depend on which others share its batch.

Today this covers the imitation and concept losses (the warm-up phase, half of the paper
profile's epochs); the alignment phase's per-member references still train one run at a time.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch.func import functional_call, stack_module_state, vmap

from ccwnet.model import CCWNet

__all__ = ["Members"]


class Members:
    """Members of one architecture (same head and widths), trained together."""

    def __init__(self, models: Sequence[CCWNet], learning_rate: float, lambda_cls: float = 1.0) -> None:
        if not models:
            raise ValueError("Members needs at least one model")
        if len({tuple(sorted(m.settings.items())) for m in models}) != 1:
            raise ValueError("Members must share one architecture (head, widths, latent)")
        self.base = copy.deepcopy(models[0])
        params, buffers = stack_module_state(list(models))
        self.params = {k: v.detach().clone().requires_grad_(True) for k, v in params.items()}
        self.buffers = buffers
        self.lambda_cls = lambda_cls
        self.optimizer = torch.optim.Adam(self.params.values(), lr=learning_rate)

    def __len__(self) -> int:
        return next(iter(self.params.values())).shape[0]

    def _loss(self, params, buffers, z, treatment, y, labelled):
        out = functional_call(self.base, (params, buffers), (z,))
        imitation = ((out.y - y) ** 2).mean()
        concept = self.base.concept_loss(out.s, out.c, treatment, labelled)
        return imitation + self.lambda_cls * concept, imitation

    def step(
        self,
        z: torch.Tensor,
        treatment: torch.Tensor,
        y: torch.Tensor,
        labelled: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One optimizer step of every member on its own minibatch: z (M, B, latent), treatment
        and labelled (M, B, P), y (M, B, A). Returns each member's imitation MSE, (M,)."""
        if labelled is None:
            labelled = torch.ones_like(treatment, dtype=torch.bool)
        loss, imitation = vmap(self._loss, in_dims=(0, 0, 0, 0, 0, 0))(
            self.params, self.buffers, z, treatment, y, labelled
        )
        self.optimizer.zero_grad()
        loss.sum().backward()
        self.optimizer.step()
        return imitation.detach()

    def member(self, m: int) -> CCWNet:
        """Member m as a plain CCWNet (a copy of its current weights)."""
        model = copy.deepcopy(self.base)
        state = {**self.params, **self.buffers}
        with torch.no_grad():
            model.load_state_dict({k: v[m].detach().clone() for k, v in state.items()})
        return model
