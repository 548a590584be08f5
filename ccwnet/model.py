"""The Causal Concept-Wrapper Network: concept module h, per-block normalisation psi, head g.

`CCWNet(latent_dim, spec, head)` maps a frozen latent z to pre-activations s (B, J, d), concept
vectors c = psi(s) and an action y = g(c) (with a final tanh). Three heads, as in appendix F:

- "cbm": vector concept bottleneck: c_j = softmax(s_j), y = tanh(sum_j P_j c_j + b);
- "capsule": c_j = squash(s_j), votes W_jk c_j dynamically routed to K action capsules
  (3 iterations, coupling softmax over the action capsules), y = tanh(mean_k P_k v_k);
- "attention": c_j = tanh(s_j), one learned query per action dimension attending over concept
  keys and values (softmax written out: no fused kernel), y_a = tanh(w_a . ctx_a + b_a).

`local_effects(s)` is the directional derivative of g o psi along u_j = s_j / (|s_j| + eps) per
concept block, (B, J, A), computed as A vector-Jacobian products with create_graph (A = 2 < J),
so that it trains through. Nothing couples samples in a batch, which that formulation needs.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from ccwnet.concepts import ConceptSpec

__all__ = ["HEADS", "CCWNet", "Forward", "squash"]

HEADS = ("cbm", "capsule", "attention")
EPS = 1e-8


class Forward(NamedTuple):
    """What one forward pass gives."""

    s: torch.Tensor
    """Pre-activations, (B, J, d)."""
    c: torch.Tensor
    """Concept vectors psi(s), (B, J, d)."""
    y: torch.Tensor
    """Action g(c), (B, A)."""


def _linear(width_in: int, width_out: int, bias: bool = True) -> nn.Linear:
    """An uninitialised Linear layer (CCWNet.reset_parameters initialises it)."""
    return nn.utils.skip_init(nn.Linear, width_in, width_out, bias=bias)


def _init_linear(m: nn.Linear, generator: torch.Generator | None) -> None:
    """nn.Linear's own default initialisation, drawn from generator."""
    nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5), generator=generator)
    if m.bias is not None:
        bound = 1.0 / math.sqrt(m.weight.shape[1]) if m.weight.shape[1] > 0 else 0.0
        nn.init.uniform_(m.bias, -bound, bound, generator=generator)


def squash(s: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Capsule squash |s|^2/(1+|s|^2) s/|s|, finite (and 0) at s = 0."""
    sq = (s * s).sum(dim, keepdim=True)
    return s * (sq / (1.0 + sq)) / torch.sqrt(sq + EPS)


class CCWNet(nn.Module):
    """Concept module, normalisation and head over a frozen latent (see the module docstring)."""

    def __init__(
        self,
        latent_dim: int,
        spec: ConceptSpec,
        head: str = "cbm",
        concept_dim: int = 8,
        action_dim: int = 2,
        hidden: tuple[int, ...] = (64,),
        capsules: int = 2,
        routing_iters: int = 3,
        generator: torch.Generator | None = None,
        logit_scale: float = 1.0,
    ) -> None:
        """generator: where the initial weights come from (None: torch's global generator);
        logit_scale: the factor from a pair's block means of s to its two logits (cbm and
        attention heads; see concept_loss)."""
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {head!r}")
        self.spec, self.head_kind = spec, head
        self.latent_dim, self.concept_dim, self.action_dim = latent_dim, concept_dim, action_dim
        self.hidden, self.capsules, self.routing_iters = tuple(hidden), capsules, routing_iters
        if not logit_scale > 0.0:
            raise ValueError(f"logit_scale must be > 0, got {logit_scale!r}")
        self.logit_scale = float(logit_scale)
        J, d, A = spec.num_concepts, concept_dim, action_dim
        layers: list[nn.Module] = []
        width = latent_dim
        for h in hidden:
            layers += [_linear(width, h), nn.Tanh()]
            width = h
        layers.append(_linear(width, J * d))
        self.concepts = nn.Sequential(*layers)
        empty = lambda *shape: nn.Parameter(torch.empty(*shape))  # noqa: E731
        if head == "cbm":
            self.P, self.b = empty(J, d, A), empty(A)
        elif head == "capsule":
            self.W, self.P = empty(J, capsules, d, d), empty(capsules, d, A)
        else:
            self.K, self.V = _linear(d, d, bias=False), _linear(d, d, bias=False)
            self.q, self.w_out, self.b = empty(A, d), empty(A, d), empty(A)
        self.reset_parameters(generator)

    @property
    def settings(self) -> dict:
        """The constructor's arguments (but the spec and generator): enough to rebuild it."""
        return {"latent_dim": self.latent_dim, "head": self.head_kind,
                "concept_dim": self.concept_dim, "action_dim": self.action_dim,
                "hidden": self.hidden, "capsules": self.capsules,
                "routing_iters": self.routing_iters, "logit_scale": self.logit_scale}  # fmt: skip

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """PyTorch's default Linear initialisation and scaled normal head weights, drawn in a
        fixed order from generator."""
        randn = lambda p: p.copy_(torch.randn(p.shape, generator=generator))  # noqa: E731
        scale = self.concept_dim**0.5
        for m in self.concepts:
            if isinstance(m, nn.Linear):
                _init_linear(m, generator)
        if self.head_kind == "cbm":
            randn(self.P).div_(scale)
            self.b.zero_()
        elif self.head_kind == "capsule":
            randn(self.W).div_(scale)
            randn(self.P).div_(scale)
        else:
            _init_linear(self.K, generator)
            _init_linear(self.V, generator)
            randn(self.q).div_(scale)
            randn(self.w_out).div_(scale)
            self.b.zero_()

    # ---------------------------------------------------------------- passes
    def preactivations(self, z: torch.Tensor) -> torch.Tensor:
        """h(z): (B, J, d)."""
        return self.concepts(z).view(len(z), self.spec.num_concepts, self.concept_dim)

    def normalize(self, s: torch.Tensor) -> torch.Tensor:
        """psi applied block by block."""
        if self.head_kind == "cbm":
            return torch.softmax(s, dim=-1)
        if self.head_kind == "capsule":
            return squash(s)
        return torch.tanh(s)

    def decode(self, c: torch.Tensor) -> torch.Tensor:
        """The head g alone: concept vectors (B, J, d) -> action (B, A)."""
        if self.head_kind == "cbm":
            return torch.tanh(torch.einsum("bjd,jda->ba", c, self.P) + self.b)
        if self.head_kind == "capsule":
            return torch.tanh(self._route(c))
        keys, values = self.K(c), self.V(c)  # (B, J, d)
        scores = torch.einsum("ad,bjd->baj", self.q, keys) / self.concept_dim**0.5
        scores = scores - scores.max(dim=-1, keepdim=True).values.detach()
        weights = scores.exp()
        alpha = weights / weights.sum(dim=-1, keepdim=True)  # softmax over concepts j
        ctx = torch.einsum("baj,bjd->bad", alpha, values)
        return torch.tanh((ctx * self.w_out).sum(-1) + self.b)

    def _route(self, c: torch.Tensor) -> torch.Tensor:
        votes = torch.einsum("jkod,bjd->bjko", self.W, c)  # u_jk = W_jk c_j
        logits = torch.zeros(votes.shape[:3], dtype=c.dtype, device=c.device)  # (B, J, K)
        for i in range(self.routing_iters):
            coupling = torch.softmax(logits, dim=2)  # each concept splits its vote over k
            v = squash((coupling.unsqueeze(-1) * votes).sum(dim=1))  # (B, K, d)
            if i + 1 < self.routing_iters:
                logits = logits + (votes * v.unsqueeze(1)).sum(-1)
        return torch.einsum("bko,koa->ba", v, self.P) / v.shape[1]

    def forward(self, z: torch.Tensor) -> Forward:
        s = self.preactivations(z)
        c = self.normalize(s)
        return Forward(s, c, self.decode(c))

    # ----------------------------------------------------------- attribution
    def local_effects(self, s: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """Delta a_j = J_{s_j}(g o psi)(s) u_j, (B, J, A); differentiable in the parameters.

        Pass the y = decode(normalize(s)) of a forward pass (with its graph) to reuse it
        rather than run the head again.
        """
        with torch.enable_grad():
            if y is None or not s.requires_grad:
                if not s.requires_grad:
                    s = s.detach().requires_grad_(True)
                y = self.decode(self.normalize(s))
            u = s / (s.norm(dim=-1, keepdim=True) + EPS)
            effects = []
            for a in range(self.action_dim):
                (grad,) = torch.autograd.grad(y[:, a].sum(), s, create_graph=True)
                effects.append((grad * u).sum(-1))
        return torch.stack(effects, dim=-1)

    # ------------------------------------------------------------- concepts
    def concept_scores(self, s: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """Per pair, the score of its first concept minus its second's, (B, P): > 0 = first."""
        # Capsule lengths, or the block means of s that serve as each pair's two logits.
        strength = c.norm(dim=-1) if self.head_kind == "capsule" else s.mean(dim=-1)
        return strength[:, self.spec.first_blocks] - strength[:, self.spec.second_blocks]

    def concept_loss(
        self,
        s: torch.Tensor,
        c: torch.Tensor,
        treatment: torch.Tensor,
        labelled: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Margin loss on capsule lengths, or cross-entropy per pair on block means of s (times
        logit_scale); labelled (B, P) leaves a row's unlabelled pairs out (None: all labelled).

        The scale matters for the attention head only: its psi = tanh saturates where block
        means grow, and cross-entropy on unscaled means grows them until half the concept
        entries sit above 0.99 (measured), flattening the head and its local effects. A larger
        scale reaches the same confidence at smaller means. CBM's softmax ignores the means."""
        target = self.spec.active_mask(treatment).to(s.dtype)  # (B, J)
        if self.head_kind == "capsule":
            length = c.norm(dim=-1)
            present = target * F.relu(0.9 - length) ** 2
            absent = 0.5 * (1.0 - target) * F.relu(length - 0.1) ** 2
            per_concept = present + absent
            if labelled is not None:
                per_concept = per_concept * labelled[:, self.spec.block_pairs].to(s.dtype)
            return per_concept.sum(-1).mean()
        means = s.mean(dim=-1) * self.logit_scale
        logits = torch.stack((means[:, self.spec.first_blocks], means[:, self.spec.second_blocks]), -1)
        labels = (~treatment.bool()).long()  # class 0 = the pair's first concept
        if labelled is None:
            return F.cross_entropy(logits.reshape(-1, 2), labels.reshape(-1))
        ce = F.cross_entropy(logits.reshape(-1, 2), labels.reshape(-1), reduction="none")
        weight = labelled.reshape(-1).to(s.dtype)
        return (ce * weight).sum() / weight.sum().clamp_min(1.0)
