"""The Causal Concept-Wrapper Network: concept module h, per-block normalisation psi, head g.

`CCWNet(latent_dim, spec, head)` maps a frozen latent z to pre-activations s (B, J, d), concept
vectors c = psi(s) and an action y = g(c) (with a final tanh). Three heads, as in appendix F:

- "cbm": vector concept bottleneck: c_j = softmax(s_j), y = tanh(sum_j P_j c_j + b);
- "capsule": c_j = squash(s_j), votes W_jk c_j dynamically routed to K action capsules
  (3 iterations, coupling softmax over the action capsules), y = tanh(mean_k P_k v_k);
- "attention": c_j = tanh(s_j), one learned query per action dimension attending over concept
  keys and values (softmax written out: no fused kernel), y_a = tanh(w_a . ctx_a + b_a).

Every head is g = combine(features(c)): `features` works on each concept block alone (the CBM's
P_j c_j, the capsule votes W_jk c_j, the attention score q_a . K c_j and value w_a . V c_j), and
`combine` mixes the blocks. An interventional hybrid swaps blocks, so it can swap their
features, computed once per row, instead of running the whole head again (ccwnet.mediation).

The arithmetic lives in `Stack`: M members of one architecture, every weight with a leading
member axis, run as batched matrix products. A `CCWNet` is a stack of one; `ccwnet.Cohort`
trains a stack of many. `local_effects(s)` is the directional derivative of g o psi along
u_j = s_j / (|s_j| + eps) per concept block, (.., B, J, A): J Jacobian-vector products written
out (forward mode) beside the head's own pass, tangent j living in block j alone, so that
training differentiates them with one ordinary backward pass. A double backward through A
vector-Jacobian products gives the same numbers at a longer causal step (docs/results.md,
"Measured design choices").
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from ccwnet.config import HEADS
from ccwnet.hybrids import mean_over_hybrids
from ccwnet.routing import route_hybrid_mean, route_rows
from ccwnet.spec import ConceptSpec

__all__ = ["HEADS", "CCWNet", "Forward", "Stack", "squash"]

EPS = 1e-8

Weights = dict[str, torch.Tensor]
"""Parameter name (a CCWNet's state-dict key) -> the members' values, stacked on axis 0."""
Tangent = torch.Tensor | None
"""A tensor that may be absent (no tangents asked for, or not at hand)."""


class Forward(NamedTuple):
    """What one forward pass gives."""

    s: torch.Tensor
    """Pre-activations, (.., B, J, d)."""
    c: torch.Tensor
    """Concept vectors psi(s), (.., B, J, d)."""
    y: torch.Tensor
    """Action g(c), (.., B, A)."""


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


def squash_jvp(
    s: torch.Tensor, ds: torch.Tensor, dim: int = -1
) -> tuple[torch.Tensor, torch.Tensor]:
    """squash(s) and its derivative along ds (which may carry extra leading axes; dim < 0).

    squash(s) = g(q) s with q = |s|^2 and g(q) = q / ((1 + q) sqrt(q + eps)), so the tangent is
    g ds + s g'(q) 2 (s . ds), where g'(q) = (q + eps - q (1 + q) / 2) / ((1 + q)^2 (q + eps)^1.5)."""
    if dim >= 0:
        raise ValueError("squash_jvp needs a negative dim (ds may have more leading axes than s)")
    q = (s * s).sum(dim, keepdim=True)
    root = torch.sqrt(q + EPS)
    g = q / ((1.0 + q) * root)
    slope = (q + EPS - 0.5 * q * (1.0 + q)) / ((1.0 + q).square() * root * (q + EPS))
    dq = 2.0 * (s * ds).sum(dim, keepdim=True)
    return s * (q / (1.0 + q)) / root, g * ds + s * (slope * dq)  # the first as squash rounds it


class Stack:
    """M members of one CCW-Net architecture: weights (M, ...) and the passes over them.

    Inputs carry the member axis first: z (M, B, latent), or (B, latent) for rows every member
    reads; every output is (M, B, ...). Members never mix: member m's outputs are those of a
    CCWNet holding its weights.
    """

    def __init__(self, spec: ConceptSpec, settings: dict, weights: Weights) -> None:
        self.spec, self.settings, self.w = spec, settings, weights
        self.head_kind = settings["head"]
        self.concept_dim, self.action_dim = settings["concept_dim"], settings["action_dim"]
        self.depth = len(settings["hidden"])
        self.logit_scale = float(settings["logit_scale"])

    def __len__(self) -> int:
        return len(self.w["concepts.0.weight"])

    def detached(self) -> Stack:
        """A frozen copy: the same passes over cloned weights that take no gradient."""
        return Stack(self.spec, self.settings, {k: v.detach().clone() for k, v in self.w.items()})

    def select(self, members: torch.Tensor | slice) -> Stack:
        """The stack of some members (indexing the weights: views for a slice)."""
        return Stack(self.spec, self.settings, {k: v[members] for k, v in self.w.items()})

    # ---------------------------------------------------------------- passes
    def preactivations(self, z: torch.Tensor) -> torch.Tensor:
        """h(z): (M, B, J, d)."""
        x = z
        for i in range(self.depth + 1):
            weight, bias = self.w[f"concepts.{2 * i}.weight"], self.w[f"concepts.{2 * i}.bias"]
            if x.dim() == 2:  # rows shared by every member: one matrix product for all
                M, out = weight.shape[:2]
                x = (x @ weight.reshape(M * out, -1).T).view(len(x), M, out).transpose(0, 1)
                x = x + bias.unsqueeze(1)
            else:
                x = torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))
            if i < self.depth:
                x = torch.tanh(x)
        return x.reshape(*x.shape[:2], self.spec.num_concepts, self.concept_dim)

    def normalize(self, s: torch.Tensor) -> torch.Tensor:
        """psi applied block by block."""
        if self.head_kind == "cbm":
            return torch.softmax(s, dim=-1)
        if self.head_kind == "capsule":
            return squash(s)
        return torch.tanh(s)

    def features(self, c: torch.Tensor) -> torch.Tensor:
        """What the head reads of each concept block alone: (M, B, J, d) -> (M, B, J, F)."""
        w = self.w
        if self.head_kind == "cbm":  # P_j^T c_j
            return torch.einsum("mbjd,mjda->mbja", c, w["P"])
        if self.head_kind == "capsule":  # votes u_jk = W_jk c_j
            votes = torch.einsum("mjkod,mbjd->mbjko", w["W"], c)
            return votes.flatten(-2)
        # q_a . K c_j / sqrt(d) and w_a . V c_j, as c_j against (K^T q_a) and (V^T w_a)
        scored = torch.cat(
            (w["q"] @ w["K.weight"] / self.concept_dim**0.5, w["w_out"] @ w["V.weight"]), dim=1
        )
        return torch.einsum("mbjd,mfd->mbjf", c, scored)

    def combine(self, f: torch.Tensor) -> torch.Tensor:
        """The head's mixing of the blocks' features: (M, B, J, F) -> the action (M, B, A)."""
        return self._combine(f)[0]

    def hybrid_mean(
        self,
        f: torch.Tensor,
        donor_f: torch.Tensor,
        donor_rows: torch.Tensor,
        block_pair: torch.Tensor,
    ) -> torch.Tensor | None:
        """The action averaged over hybrids of the queries' features f (M, B, J, F): hybrid
        (b, s)'s block j from donor_f's row donor_rows[m, b, s, block_pair[j]] (-1: the query's
        own), compiled and never written out (ccwnet.routing, ccwnet.hybrids) where
        `compiled_hybrids`; None elsewhere (the caller writes the hybrids out)."""
        if not self.compiled_hybrids(f.device) or torch.is_grad_enabled():
            return None
        if self.head_kind != "capsule":
            return mean_over_hybrids(
                self.head_kind, f, donor_f, donor_rows, block_pair, self.w["b"]
            )
        shape = (self.settings["capsules"], self.concept_dim)
        return route_hybrid_mean(
            f.unflatten(-1, shape),
            donor_f.unflatten(-1, shape),
            donor_rows,
            block_pair,
            self.w["P"],
            self.settings["routing_iters"],
        )

    @staticmethod
    def compiled_hybrids(device: torch.device | str) -> bool:
        """Whether hybrid_mean combines hybrids where they are read (on the CPU, grad off):
        then a pass of the estimates needs no memory for them."""
        return torch.device(device).type == "cpu"

    def _combine(
        self, f: torch.Tensor, df: torch.Tensor | None = None, owner: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, Tangent]:
        """combine(f), and with tangents df (M, B, J, F) the derivatives along each block's own
        tangent (tangent j moves block j alone), (M, B, J, A); with owner (M, B, T) block
        indices, only those blocks' (0 on the others), which the capsule head's routing
        carries alone (T tangents instead of J). The capsule head's rows that need no gradient
        go to its compiled routing (ccwnet.routing).

        The features are laid out rows-last, (J, F, M, B), for the mixing: every reduction
        then runs over an outer axis, vectorised along the rows: torch's kernels are slow over
        the tiny inner axes (J = 4, K = 2, A = 2)."""
        w, A = self.w, self.action_dim
        compiled = f.device.type == "cpu" and not torch.is_grad_enabled()
        if self.head_kind == "capsule" and df is None and compiled:
            M, R, J, _ = f.shape
            votes = f.reshape(M, R, J, self.settings["capsules"], self.concept_dim)
            return route_rows(votes, w["P"], self.settings["routing_iters"]), None
        x = f.permute(2, 3, 0, 1).contiguous()
        dx = None if df is None else df.permute(2, 3, 0, 1).contiguous()
        if self.head_kind == "cbm":
            y = torch.tanh(x.sum(dim=0) + w["b"].T.unsqueeze(-1))  # (A, M, B)
            dpre = dx  # tangent t moves block t's term of the sum alone: (T, A, M, B)
        elif self.head_kind == "capsule":
            J, F, M, B = x.shape
            shape = (-1, self.settings["capsules"], self.concept_dim, M, B)
            own = None if owner is None or dx is None else owner.permute(2, 0, 1)  # (T, M, B)
            if own is not None:  # tangent t moves block own[t] alone
                dx = dx.gather(0, own.unsqueeze(1).expand(-1, F, M, B))
            pre, dpre = self._route(x.view(shape), None if dx is None else dx.view(shape), own)
            y = torch.tanh(pre)
        else:
            scores, values = x[:, :A], x[:, A:]
            scores = scores - scores.max(dim=0, keepdim=True).values.detach()
            weights = scores.exp()
            alpha = weights / weights.sum(dim=0, keepdim=True)  # softmax over concepts j
            context = (alpha * values).sum(dim=0)
            y = torch.tanh(context + w["b"].T.unsqueeze(-1))
            # d context along block t: alpha_t (d score_t (value_t - context) + d value_t)
            dpre = None if dx is None else alpha * (dx[:, :A] * (values - context) + dx[:, A:])
        effects = None if dpre is None else ((1.0 - y * y) * dpre).permute(2, 3, 0, 1)
        if effects is not None and owner is not None:  # the owners' effects in place, 0 elsewhere
            index = owner.unsqueeze(-1).expand(*owner.shape, A)
            if effects.shape[2] != owner.shape[2]:
                effects = effects.gather(2, index)
            effects = effects.new_zeros(*effects.shape[:2], x.shape[0], A).scatter(
                2, index, effects
            )
        return y.permute(1, 2, 0), effects

    def _route(
        self, votes: torch.Tensor, dvotes: Tangent = None, owner: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, Tangent]:
        """Dynamic routing of votes (J, K, d, M, B) to K action capsules, read out before the
        tanh (A, M, B); with dvotes (T, K, d, M, B), the readout's derivative along each
        tangent, (T, A, M, B): tangent t moves the votes of block owner[t] (T, M, B) alone
        (owner None: T = J, tangent t moves block t). The forward-mode derivative of every
        line below."""
        iters = self.settings["routing_iters"]
        K = votes.shape[1]
        tangents = dvotes is not None
        if tangents:  # which tangent moves which block, and the index of its block's couplings
            owns = self._owns(owner, votes)
            at_owner = None if owner is None else owner.unsqueeze(1).expand(-1, K, -1, -1)
        logits = dlogits = ds = None  # logits (J, K, M, B); zero at first: every coupling 1/K
        for i in range(iters):
            if logits is None:
                s = votes.sum(dim=0) / K  # (K, d, M, B)
                if tangents:
                    ds = dvotes / K  # (T, K, d, M, B): tangent t is block t's votes
            else:  # each concept splits its vote over the capsules k: a softmax over axis 1
                e = (logits - logits.max(dim=1, keepdim=True).values).exp()
                coupling = e / e.sum(dim=1, keepdim=True)
                s = (coupling.unsqueeze(2) * votes).sum(dim=0)
                if tangents:
                    dcoupling = coupling * (dlogits - (coupling * dlogits).sum(dim=2, keepdim=True))
                    mine = (
                        coupling if at_owner is None else coupling.gather(0, at_owner)
                    )  # (T, K, M, B)
                    ds = (dcoupling.unsqueeze(3) * votes).sum(dim=1) + mine.unsqueeze(2) * dvotes
            if tangents:
                v, dv = squash_jvp(s, ds, dim=-3)  # v (K, d, M, B), dv (T, K, d, M, B)
            else:
                v = squash(s, dim=1)
            if i + 1 < iters:
                agreement = (votes * v.unsqueeze(0)).sum(dim=2)
                logits = agreement if logits is None else logits + agreement
                if tangents:  # u_jk . dv_k for every j, and du_tk . v_k for the tangent's own block
                    own = (dvotes * v.unsqueeze(0)).sum(dim=2)  # (T, K, M, B)
                    dagreement = (votes.unsqueeze(0) * dv.unsqueeze(1)).sum(
                        dim=3
                    ) + owns * own.unsqueeze(1)
                    dlogits = dagreement if dlogits is None else dlogits + dagreement
        M, B = v.shape[2:]
        P = self.w["P"].reshape(M, -1, self.action_dim)
        pre = torch.bmm(v.permute(2, 3, 0, 1).reshape(M, B, -1), P) / K  # (M, B, A)
        dpre = None
        if tangents:
            T = dv.shape[0]
            flat = dv.permute(3, 0, 4, 1, 2).reshape(M, T * B, -1)  # (M, T B, K d)
            dpre = (torch.bmm(flat, P) / K).view(M, T, B, -1).permute(1, 3, 0, 2)
        return pre.permute(2, 0, 1), dpre

    @staticmethod
    def _owns(owner: torch.Tensor | None, votes: torch.Tensor) -> torch.Tensor:
        """(T, J, 1, M, B) or (J, J, 1, 1, 1): 1 where tangent t moves block j."""
        J = votes.shape[0]
        if owner is None:
            return torch.eye(J, dtype=votes.dtype, device=votes.device).view(J, J, 1, 1, 1)
        blocks = torch.arange(J, device=votes.device).view(1, J, 1, 1)
        return (owner.unsqueeze(1) == blocks).to(votes.dtype).unsqueeze(2)

    def decode(self, c: torch.Tensor) -> torch.Tensor:
        """The head g alone: concept vectors (M, B, J, d) -> action (M, B, A)."""
        return self.combine(self.features(c))

    def forward(self, z: torch.Tensor) -> Forward:
        s = self.preactivations(z)
        c = self.normalize(s)
        return Forward(s, c, self.decode(c))

    __call__ = forward

    # ----------------------------------------------------------- attribution
    def _normalize_along_direction(self, s: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """psi's derivative at s along each block's own direction u_j = s_j / (|s_j| + eps)."""
        u = s / (s.norm(dim=-1, keepdim=True) + EPS)
        if self.head_kind == "cbm":  # softmax
            return c * (u - (c * u).sum(dim=-1, keepdim=True))
        if self.head_kind == "capsule":
            return squash_jvp(s, u)[1]
        return (1.0 - c * c) * u  # tanh

    def decode_with_effects(
        self, s: torch.Tensor, c: torch.Tensor | None = None, treatment: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The action (M, B, A) and the local effects (M, B, J, A) of pre-activations s in one
        pass (c = normalize(s) if already at hand); both differentiable in the weights and s.
        With treatment (M, B, P), only the active concepts' effects, 0 on the others: all the
        alignment loss reads, at P tangents of the capsule routing instead of J."""
        c = self.normalize(s) if c is None else c
        owner = None if treatment is None else self.spec.active_blocks(treatment)
        # The features are linear in each block's concept vector, so a block's feature tangent
        # is its features of psi's tangent.
        f, df = self.features(c), self.features(self._normalize_along_direction(s, c))
        return self._combine(f, df, owner)

    def local_effects(self, s: torch.Tensor, treatment: torch.Tensor | None = None) -> torch.Tensor:
        """Delta a_j = J_{s_j}(g o psi)(s) u_j, (M, B, J, A); differentiable in the weights and
        s while grad mode is on. With treatment (M, B, P), the active concepts' alone (0 on the
        others), as decode_with_effects."""
        return self.decode_with_effects(s, None, treatment)[1]

    # ------------------------------------------------------------- concepts
    def concept_scores(self, s: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """Per pair, the score of its first concept minus its second's, (M, B, P): > 0 = first."""
        # Capsule lengths, or the block means of s that serve as each pair's two logits.
        strength = c.norm(dim=-1) if self.head_kind == "capsule" else s.mean(dim=-1)
        return strength[..., self.spec.first_blocks] - strength[..., self.spec.second_blocks]

    def concept_loss(
        self,
        s: torch.Tensor,
        c: torch.Tensor,
        treatment: torch.Tensor,
        labelled: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per member (M,): margin loss on capsule lengths, or cross-entropy per pair on block
        means of s (times logit_scale); treatment and labelled (M, B, P); labelled leaves a
        row's unlabelled pairs out (None: all labelled). See CCWNet.concept_loss."""
        M, B = s.shape[:2]
        target = self.spec.active_mask(treatment.reshape(M * B, -1)).view(M, B, -1).to(s.dtype)
        if self.head_kind == "capsule":
            length = c.norm(dim=-1)
            present = target * F.relu(0.9 - length) ** 2
            absent = 0.5 * (1.0 - target) * F.relu(length - 0.1) ** 2
            per_concept = present + absent
            if labelled is not None:
                per_concept = per_concept * labelled[..., self.spec.block_pairs].to(s.dtype)
            return per_concept.sum(-1).mean(-1)
        means = s.mean(dim=-1) * self.logit_scale
        logits = torch.stack(
            (means[..., self.spec.first_blocks], means[..., self.spec.second_blocks]), -1
        )
        labels = (~treatment.bool()).long()  # class 0 = the pair's first concept
        ce = F.cross_entropy(logits.reshape(-1, 2), labels.reshape(-1), reduction="none").view(
            M, -1
        )
        if labelled is None:
            return ce.mean(-1)
        weight = labelled.reshape(M, -1).to(s.dtype)
        return (ce * weight).sum(-1) / weight.sum(-1).clamp_min(1.0)


class CCWNet(nn.Module):
    """Concept module, normalisation and head over a frozen latent (see the module docstring):
    one member, whose passes are a `Stack` of one over its parameters."""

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
        return {
            "latent_dim": self.latent_dim,
            "head": self.head_kind,
            "concept_dim": self.concept_dim,
            "action_dim": self.action_dim,
            "hidden": self.hidden,
            "capsules": self.capsules,
            "routing_iters": self.routing_iters,
            "logit_scale": self.logit_scale,
        }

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

    def stack(self) -> Stack:
        """This model as a stack of one (its parameters themselves, with a member axis)."""
        return Stack(
            self.spec, self.settings, {k: v.unsqueeze(0) for k, v in self.named_parameters()}
        )

    def frozen_decoder(self) -> Stack:
        """A frozen copy of the head, for references: what later training cannot move."""
        return self.stack().detached()

    # ---------------------------------------------------------------- passes
    def preactivations(self, z: torch.Tensor) -> torch.Tensor:
        """h(z): (B, J, d)."""
        return self.stack().preactivations(z.unsqueeze(0))[0]

    def normalize(self, s: torch.Tensor) -> torch.Tensor:
        """psi applied block by block."""
        return self.stack().normalize(s)

    def decode(self, c: torch.Tensor) -> torch.Tensor:
        """The head g alone: concept vectors (B, J, d) -> action (B, A)."""
        return self.stack().decode(c.unsqueeze(0))[0]

    def forward(self, z: torch.Tensor) -> Forward:
        s = self.preactivations(z)
        c = self.normalize(s)
        return Forward(s, c, self.decode(c))

    # ----------------------------------------------------------- attribution
    def local_effects(self, s: torch.Tensor) -> torch.Tensor:
        """Delta a_j = J_{s_j}(g o psi)(s) u_j, (B, J, A); differentiable in the parameters."""
        return self.stack().local_effects(s.unsqueeze(0))[0]

    # ------------------------------------------------------------- concepts
    def concept_scores(self, s: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """Per pair, the score of its first concept minus its second's, (B, P): > 0 = first."""
        return self.stack().concept_scores(s, c)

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
        entries sit above 0.99 (docs/definitions.md), flattening the head and its local effects. A larger
        scale reaches the same confidence at smaller means. CBM's softmax ignores the means."""
        lab = None if labelled is None else labelled.unsqueeze(0)
        return self.stack().concept_loss(
            s.unsqueeze(0), c.unsqueeze(0), treatment.unsqueeze(0), lab
        )[0]
