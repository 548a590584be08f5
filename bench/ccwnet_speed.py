"""CCW-Net training-step throughput per head: plain (imitation + concept loss) vs causal
(plus the local effects and the masked-cosine alignment loss), measured in one process.

The ratio causal/plain (time per step) is the cost of alignment in the loop; the target is at
most 4 for every head. Then the warm-up step of 10 members of one head (seeds and regimes) as
one batched model (`ccwnet.batched.Members`) against the same 10 steps run one model at a time.
Targets are fixed random vectors: their estimation runs once per epoch, outside the step, and
is reported apart: samples/s of the alignment targets as the trainer estimates them now (IE_j
alone) against the full estimate it used to make every epoch (IE_j and the joint swap behind TE,
which only phi_mu needs), with S = 32 draws as in the profiles. Last, the matching of one
dataset, which every run used to redo and the `donors` stage now does once.
"""

from __future__ import annotations

import argparse
import time

import torch

from ccwnet import HEADS, CCWNet, ConceptSpec
from ccwnet.batched import Members
from ccwnet.donors import build_donors
from ccwnet.mediation import ReferenceSet, draw_pool, effects_from_pool, indirect_from_pool
from ccwnet.train import Dataset, cosine
from pipeline.config import get_profile

SPEC = ConceptSpec(pairs=(("Lead", "Lag"), ("Climb", "Dive")))


def _step_seconds(net: CCWNet, batch, causal: bool, steps: int) -> float:
    z, t, y, ie = batch
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)

    def step() -> None:
        out = net(z)
        loss = ((out.y - y) ** 2).mean() + net.concept_loss(out.s, out.c, t)
        if causal:
            mask = SPEC.active_mask(t).float()
            loss = loss + 0.05 * (mask * (1 - cosine(net.local_effects(out.s, out.y), ie))).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    return _timed(step, steps)


def _timed(step, steps: int, warmup: int = 5) -> float:
    """Seconds per call of step(), after `warmup` untimed calls."""
    for _ in range(warmup):
        step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    return (time.perf_counter() - start) / steps


def _members_ratio(head: str, members: int, b: int, latent: int, steps: int, g) -> tuple[float, float]:
    """Seconds per warm-up step of `members` models, one at a time and batched."""
    models = [CCWNet(latent, SPEC, head, generator=torch.Generator().manual_seed(s))
              for s in range(members)]  # fmt: skip
    z = torch.randn(members, b, latent, generator=g)
    t = torch.rand(members, b, 2, generator=g) < 0.5
    y = torch.rand(members, b, 2, generator=g) * 2 - 1
    opts = [torch.optim.Adam(m.parameters(), lr=1e-4) for m in models]

    def one_at_a_time() -> None:
        for i, (net, opt) in enumerate(zip(models, opts, strict=True)):
            out = net(z[i])
            loss = ((out.y - y[i]) ** 2).mean() + net.concept_loss(out.s, out.c, t[i])
            opt.zero_grad()
            loss.backward()
            opt.step()

    batched = Members(models, learning_rate=1e-4)
    return _timed(one_at_a_time, steps), _timed(lambda: batched.step(z, t, y), steps)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--latent", type=int, default=get_profile("default").latent_width,
                        help="latent width (default: the default profile's Z)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    b, latent = args.batch, args.latent
    batch = (torch.randn(b, latent, generator=g), torch.rand(b, 2, generator=g) < 0.5,
             torch.rand(b, 2, generator=g) * 2 - 1, torch.randn(b, 4, 2, generator=g))  # fmt: skip
    print(f"ccwnet bench: batch {b}, latent {latent}, d 8, one thread")
    for head in HEADS:
        torch.manual_seed(0)
        net = CCWNet(latent, SPEC, head)
        plain = _step_seconds(net, batch, False, args.steps)
        causal = _step_seconds(net, batch, True, args.steps)
        print(f"  {head:9s}: plain {b / plain:8.0f} samples/s, causal {b / causal:8.0f} samples/s, "
              f"ratio {causal / plain:.2f} (target <= 4)")  # fmt: skip
    # The per-epoch estimator: pooled donors re-read through the frozen decoder.
    n, p = 20_000, 24
    x = torch.randn(n, p, generator=g)
    treat = torch.rand(n, 2, generator=g) < 0.5
    for head in HEADS:
        torch.manual_seed(0)
        net = CCWNet(latent, SPEC, head)
        with torch.no_grad():
            med = net(torch.randn(n, latent, generator=g)).c
        ref = ReferenceSet.build(x, treat, med)
        start = time.perf_counter()
        pool = draw_pool(ref, x[:4096], treat[:4096], 32, g)
        built = time.perf_counter() - start
        args_ = (net.spec, net.decode, med, treat[:4096], med[:4096], pool, 32, g)
        full = _timed(lambda: effects_from_pool(*args_), 3, warmup=1)  # noqa: B023
        alone = _timed(lambda: indirect_from_pool(*args_), 3, warmup=1)  # noqa: B023
        print(f"  {head:9s}: targets (S = 32) {4096 / alone:8.0f} samples/s as IE alone, "
              f"{4096 / full:8.0f} as the full estimate: speed-up {full / alone:.2f}x "
              f"(pool built at {4096 / built:.0f} samples/s, 20k references)")  # fmt: skip
    data = Dataset(torch.zeros(n, 1), x, treat, torch.zeros(n, 2))
    start = time.perf_counter()
    build_donors(data, data.take(torch.arange(4096)), data.take(torch.arange(4096)), 1.5, 0.25, 32, 0)
    once = time.perf_counter() - start
    runs = len(HEADS) * 2 * 3
    print(f"  matching a 20k-row dataset (folds, validation and test pools): {once:.1f} s, once for "
          f"the {runs} runs of the default profile instead of once per run: speed-up {runs}x")  # fmt: skip
    members = 10
    for head in HEADS:
        alone, together = _members_ratio(head, members, b, latent, max(10, args.steps // 3), g)
        print(f"  {head:9s}: {members} members' warm-up step, one at a time {members * b / alone:8.0f} "
              f"samples/s, batched {members * b / together:8.0f} samples/s, "
              f"speed-up {alone / together:.2f}x")  # fmt: skip


if __name__ == "__main__":
    main()
