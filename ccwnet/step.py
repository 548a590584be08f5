"""One training step of a cohort (ccwnet.cohort): its rows, its loss over every member, the
gradients, per-member clipping and Adam's update, eagerly or compiled as one graph.

Loss = MSE(y_hat, y) + lambda_cls * L_cls + lambda_align * mean_b sum_j m_j (1 - cos(Da_j, IE_j)),
each member's part reaching its own weights alone.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import torch

from ccwnet.explain import cosine
from ccwnet.model import Stack
from ccwnet.optim import Adam, adam_update_, clip_per_member
from ccwnet.spec import ConceptSpec

__all__ = [
    "Batch",
    "Group",
    "alignment_loss",
    "compile_step",
    "compiled_step",
    "gather",
    "groups",
    "step_loss",
    "train_step",
]


class Batch(NamedTuple):
    """One training step's rows, per member (axis 0), and what the causal members align to."""

    z: torch.Tensor
    """Latent rows, (M, B, latent)."""
    t: torch.Tensor
    """Treatments, (M, B, P)."""
    y: torch.Tensor
    """The expert's actions, (M, B, A)."""
    labelled: torch.Tensor | None
    """Which pairs each row labels, (M, B, P); None: all."""
    ie: torch.Tensor | None
    """The causal members' targets IE_j, (C, B, J, A); None when no member aligns."""
    on: torch.Tensor | None
    """Where the alignment loss reads them, (C, B, J) (see Cohort._align_rows)."""


class Group(NamedTuple):
    """Members whose head runs apart in a step."""

    members: slice | torch.Tensor
    """The members, as a slice where contiguous (views of the weights), else as indices."""
    index: torch.Tensor
    """Their indices."""
    causal: bool
    """Whether they align."""


def groups(M: int, causal: list[int], device: str) -> list[Group]:
    """The members whose head runs apart in a step: everyone alike when no member or every
    member aligns, else the baseline members and the causal ones (the stage lists baselines
    first, so that each is a slice)."""
    everyone = torch.arange(M, device=device)
    if not causal or len(causal) == M:
        return [Group(slice(0, M), everyone, bool(causal))]
    baseline = [m for m in range(M) if m not in causal]
    return [
        Group(_members(ms, device), everyone[ms], is_causal)
        for ms, is_causal in ((baseline, False), (causal, True))
    ]


def _members(ms: list[int], device: str) -> slice | torch.Tensor:
    """Members ms (ascending) as a slice when contiguous, else as an index tensor."""
    if ms == list(range(ms[0], ms[-1] + 1)):
        return slice(ms[0], ms[-1] + 1)
    return torch.as_tensor(ms, device=device)


def gather(table: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """table[idx] for an index of any shape, as one index_select of whole rows (faster than
    advanced indexing for a (members, batch) index into the latent)."""
    return table.index_select(0, idx.reshape(-1)).view(*idx.shape, *table.shape[1:])


def alignment_loss(effects: torch.Tensor, ie: torch.Tensor, on: torch.Tensor) -> torch.Tensor:
    """(C,) mean over the batch of sum_j on_j (1 - cos(Da_j, IE_j))."""
    return (on * (1.0 - cosine(effects, ie))).sum(-1).mean(-1)


def step_loss(
    params: dict[str, torch.Tensor],
    batch: Batch,
    lam: torch.Tensor,
    *,
    spec: ConceptSpec,
    settings: dict,
    groups: list[Group],
    lambda_cls: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step's loss of a cohort over its members' rows, a sum in which each member's loss
    reaches its own weights alone; and per member, detached, the imitation MSE and the
    alignment loss (0 where not aligning). A plain function of tensors, so that torch.compile
    can take it whole."""
    z, t, y, labelled, ie, on = batch
    stack = Stack(spec, settings, params)
    s_all = stack.preactivations(z)
    M = s_all.shape[0]
    loss = s_all.new_zeros(())
    imitation, alignment = s_all.new_zeros(M), s_all.new_zeros(M)
    for members, where, is_causal in groups:
        sub, s, tm = stack.select(members), s_all[members], t[members]
        c = sub.normalize(s)
        if is_causal:
            y_hat, effects = sub.decode_with_effects(s, c, tm)  # the active concepts alone
        else:
            y_hat = sub.decode(c)
        imit = (y_hat - y[members]).square().mean(dim=(1, 2))
        part = imit + lambda_cls * sub.concept_loss(
            s, c, tm, None if labelled is None else labelled[members]
        )
        if is_causal:
            align = alignment_loss(effects, ie, on)
            part = part + lam[where] * align
            alignment = alignment.index_add(0, where, align.detach())
        loss = loss + part.sum()
        imitation = imitation.index_add(0, where, imit.detach())
    return loss, imitation, alignment


def train_step(
    params: dict[str, torch.Tensor],
    optimizer: Adam,
    batch: Batch,
    lam: torch.Tensor,
    *,
    max_norm: float,
    **loss_settings: Any,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One training step of a cohort, in place: the gradients of step_loss, each member's
    clipped to norm max_norm by its own norm (0: no clipping), and the optimizer's update;
    returns, per member, the imitation MSE and the alignment loss. The eager step;
    compiled_step is the same step as one graph."""
    loss, imitation, alignment = step_loss(params, batch, lam, **loss_settings)
    grads = torch.autograd.grad(loss, list(params.values()))
    if max_norm > 0.0:
        clip_per_member(grads, max_norm)
    optimizer.step(params.values(), grads)
    return imitation.detach(), alignment.detach()


def compiled_step(
    params: dict[str, torch.Tensor],
    state: tuple[list[torch.Tensor], list[torch.Tensor]],
    batch: Batch,
    lam: torch.Tensor,
    step_size: torch.Tensor,
    bias2_sqrt: torch.Tensor,
    *,
    max_norm: float,
    **loss_settings: Any,
) -> tuple[torch.Tensor, torch.Tensor]:
    """train_step as a function of tensors that torch.compile takes whole (forward, backward,
    clipping and Adam's update as one graph): gradients by torch.func, Adam's arithmetic on
    its moments `state` (ccwnet.optim.adam_update_), its step size and bias correction given."""

    def loss(p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        total, imitation, alignment = step_loss(p, batch, lam, **loss_settings)
        return total, (imitation, alignment)

    grads, (imitation, alignment) = torch.func.grad(loss, has_aux=True)(params)
    if max_norm > 0.0:
        clip_per_member(list(grads.values()), max_norm)
    with torch.no_grad():
        adam_update_(
            list(params.values()), [grads[k] for k in params], state, step_size, bias2_sqrt
        )
    return imitation, alignment


def compile_step() -> Callable[..., tuple[torch.Tensor, torch.Tensor]]:
    """compiled_step through torch.compile, compiling in this process (a stage's workers are
    pool processes, which may not start the compiler's own workers)."""
    import torch._inductor.config

    torch._inductor.config.compile_threads = 1
    return _without_outer_loop_fusion(torch.compile(compiled_step, dynamic=False))


def _without_outer_loop_fusion(fn: Callable[..., Any]) -> Callable[..., Any]:
    """fn (a torch.compile'd function), compiling with the C++ backend's outer-loop fusion off.

    Torch 2.13's inductor fails (KeyError in CppScheduling's outer-loop fusion with a local
    buffer) on the attention head's step, whose clipped Adam update fuses over the member
    axis; without that fusion every head compiles."""
    from torch._inductor.codegen.cpp import CppScheduling

    @functools.wraps(fn)
    def call(*args: Any, **kwargs: Any) -> Any:
        saved = CppScheduling.can_fuse_vertical_outer_loop
        CppScheduling.can_fuse_vertical_outer_loop = lambda self, node1, node2: False
        try:
            return fn(*args, **kwargs)
        finally:
            CppScheduling.can_fuse_vertical_outer_loop = saved

    return call
