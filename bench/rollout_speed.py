"""Rollout throughput (samples/s) and parallel efficiency, measured in one process.

Runs the `rollouts` stage's own `collect` (flights, row conversion and the parquet writer) on the
same episodes with one worker and with N, and reports samples/s for both and the parallel
efficiency rate_N / (N * rate_1), with the extrapolated time of the paper profile's 500k samples.
The expert flown is data/default/expert/policy.zip when it exists; otherwise an untrained
backbone of the default shape with a zero head (holds 1 g, wings level: flights end when the lead
is lost, so resets weigh more than in real rollouts).
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline.flying.backbone import Backbone
from pipeline.infra.provenance import read_profile
from pipeline.profiles import get_profile
from pipeline.stages.rollouts import collect


def _fallback_backbone(latent_dim: int, hidden: tuple[int, ...], obs_dim: int) -> Backbone:
    rng = np.random.default_rng(0)
    widths = [obs_dim, *hidden, latent_dim]
    layers = [
        (rng.normal(0, 1 / np.sqrt(a), (b, a)), np.zeros(b)) for a, b in itertools.pairwise(widths)
    ]
    return Backbone(layers, (np.zeros((2, latent_dim)), np.zeros(2)), -np.ones(2), np.ones(2))


def _rate(profile, backbone: Backbone, workers: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        rows = collect(profile, backbone, Path(tmp) / "r.parquet", workers=workers)
        return rows / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=24_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--policy", type=Path, default=Path("data/default/expert/policy.zip"))
    args = parser.parse_args(argv)
    base = get_profile("default")
    profile = replace(base, rollouts=replace(base.rollouts, samples=args.samples))
    if args.policy.is_file():
        trained = read_profile(args.policy.parent / "config.json", "expert").expert
        backbone, which = Backbone.load(args.policy, trained), str(args.policy)
    else:
        from aircraft.trail_env import OBSERVATION_NAMES

        e = base.expert
        backbone = _fallback_backbone(e.latent_dim, e.hidden, len(OBSERVATION_NAMES))
        which = "untrained backbone (no trained expert found)"
    one = _rate(profile, backbone, 1)
    many = _rate(profile, backbone, args.workers)
    efficiency = many / (args.workers * one)
    paper = get_profile("paper").rollouts.samples
    print(f"rollouts bench ({which}, {args.samples} samples per run):")
    print(f"  1 worker: {one:.0f} samples/s; {args.workers} workers: {many:.0f} samples/s")
    print(f"  parallel efficiency {efficiency:.2f} (target >= 0.8)")
    print(f"  paper profile's {paper} samples at this rate: {paper / many / 60:.1f} min")


if __name__ == "__main__":
    main()
