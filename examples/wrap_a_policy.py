"""Wrap a policy that has nothing to do with aircraft with CCW-Net, and measure its alignment.

The policy: a frozen tanh MLP that steers a point robot towards a target, from six
observations (target offset dx, dy, own velocity vx, vy, and two distractors). Its last hidden
layer is the latent Z that CCW-Net reads. Two concept pairs, labelled from the observations:
Ahead/Behind (the target ahead, dx > 0) and Left/Right (the target to the left, dy > 0).

    python examples/wrap_a_policy.py            # about 20 s on 2 cores

prints, for the baseline (lambda_align = 0) and causal regimes, the held-out imitation MSE,
each pair's concept accuracy and the causal alignment: the mean cosine between the concepts'
local effects on the action and their interventional effects estimated from the data.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import torch

from ccwnet import Cohort, ConceptSpec, Dataset, TrainConfig

SPEC = ConceptSpec(pairs=(("Ahead", "Behind"), ("Left", "Right")))


def frozen_policy(generator: torch.Generator) -> tuple[torch.nn.Module, torch.nn.Module]:
    """The policy as (body: x -> latent z, head: z -> action), weights fixed."""
    body = torch.nn.Sequential(torch.nn.Linear(6, 32), torch.nn.Tanh())
    head = torch.nn.Linear(32, 2)
    with torch.no_grad():
        for layer in (body[0], head):
            layer.weight.copy_(torch.randn(layer.weight.shape, generator=generator) * 0.6)
            layer.bias.zero_()
        # Steer along the target offset: the action leans on dx and dy through the latent.
        body[0].weight[:8, 0] += 1.5
        body[0].weight[8:16, 1] += 1.5
    return body.requires_grad_(False), head.requires_grad_(False)


def dataset(n: int, body, head, generator: torch.Generator) -> Dataset:
    """n observations, their latents, their concept labels and the policy's actions."""
    x = torch.randn(n, 6, generator=generator)
    z = body(x)
    y = torch.tanh(head(z))
    ahead, left = x[:, 0] > 0.0, x[:, 1] > 0.0
    return Dataset(z, x, torch.stack((ahead, left), dim=1), y)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=4000, help="training rows")
    parser.add_argument("--epochs", type=int, default=10)
    args = parser.parse_args(argv)
    gen = torch.Generator().manual_seed(0)
    body, head = frozen_policy(gen)
    train, val, test = (dataset(n, body, head, gen) for n in (args.samples, 1000, 1000))
    base = TrainConfig(
        head="cbm",
        concept_dim=4,
        hidden=(32,),
        epochs=args.epochs,
        warmup_epochs=args.epochs // 2,
        learning_rate=3e-3,
    )
    print(f"{'regime':9s} {'test MSE':>9s} {'Acc-AB':>7s} {'Acc-LR':>7s} {'alignment':>9s}")
    regimes = {
        "baseline": replace(base, lambda_align=0.0),
        "causal": replace(base, lambda_align=0.2),
    }
    cohort = Cohort(SPEC, list(regimes.values()), train, val)  # both runs as one stacked model
    cohort.fit()
    wrappers = {regime: cohort.wrapper(m) for m, regime in enumerate(regimes)}
    for regime, wrapper in wrappers.items():
        m = wrapper.metrics(test)
        print(
            f"{regime:9s} {m['mse']:9.4f} {m['acc_Ahead_Behind']:7.3f} {m['acc_Left_Right']:7.3f} "
            f"{m['alignment']:9.3f}"
        )
    # Explaining new rows needs only the rows: the fitted wrapper holds its references.
    row = wrappers["causal"].explain(test.take(torch.arange(1)))
    active = [2 * p + (0 if on else 1) for p, on in enumerate(test.treatment[0].tolist())]
    print(
        "\nfirst test row: what each active concept does to the action, the wrapper's local "
        "effect against the data's interventional effect:"
    )
    for j in active:
        local, data = (f"{v[0, j, 0]:+.3f}, {v[0, j, 1]:+.3f}" for v in (row.effects, row.ie))
        print(f"  {SPEC.names[j]:7s} ({local}) against ({data})")


if __name__ == "__main__":
    main()
