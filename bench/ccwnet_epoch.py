"""Where one epoch's time goes, per head, at a profile's own settings and on its own data.

Reads a data folder's rollouts and labels (`make labels PROFILE=...` first), builds each head's
cohort as stage `ccwnet` does (the seeds' warm-up members, then every seed's baseline and causal
member forked from them) and times, one thread, one epoch of each part: a warm-up epoch, then
an aligning epoch's references (the reference models' features of both folds), the causal
members' targets, the training steps (with the local effects in forward mode, as trained, and,
unless the profile compiles its steps, as reverse-mode vector-Jacobian products through a
double backward, the formulation before) and the validation; each kind of training epoch
runs twice, and what the first took more (allocations and, with TrainConfig.compile,
compiling) is reported as `compiling`, counted once in the projection. Donors
are drawn at random from the folds: matching happens once per stage, not per epoch, so it is
not timed. Prints seconds per part and head, and what the profile's warm-up and aligning
epochs come to per head at those rates.

    python -m bench.ccwnet_epoch --profile paper --data data/paper [--rows 65536]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from bench.ccwnet_speed import SPEC, _random_donors, reverse_mode_effects
from ccwnet import Cohort, Dataset
from ccwnet.model import Stack
from pipeline.profiles import get_profile
from pipeline.tables.splits import load_split


def _subset(data: Dataset, rows: int) -> Dataset:
    """The first `rows` rows (all when rows is 0 or more than there are)."""
    if rows <= 0 or rows >= len(data):
        return data
    return data.take(torch.arange(rows))


def _seconds(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def epoch_parts(
    profile_name: str, splits: dict[str, Dataset], head: str, rows: int
) -> dict[str, float]:
    """Seconds of each part of one epoch of `head`'s cohort on `rows` of the training split (see
    the module docstring)."""
    cfg = get_profile(profile_name).ccwnet
    train, val = _subset(splits["train"], rows), splits["val"]
    seeds = list(cfg.seeds)
    warm = Cohort(
        SPEC,
        [cfg.run_config(head, s, 0.0) for s in seeds],
        train,
        val,
        donors=_random_donors(train, val, cfg.train.pool_size),
    )
    # Every kind of epoch twice: the first also pays for one-time allocations and, with
    # TrainConfig.compile, for compiling its steps (the difference is reported as such).
    first = _seconds(lambda: warm._epoch(False))
    out = {"warm-up epoch": _seconds(lambda: warm._epoch(False))}
    compiling = max(0.0, first - out["warm-up epoch"])
    runs = [cfg.run_config(head, s, lam) for lam in cfg.regimes.values() for s in seeds]
    cohort = warm.fork(runs, [seeds.index(r.seed) for r in runs])
    cohort._start_alignment()
    folds: list[torch.Tensor] = []
    out["references"] = _seconds(lambda: folds.extend(cohort._fold_features()))
    out["targets"] = _seconds(lambda: setattr(cohort, "targets", cohort._compute_targets(folds)))
    first = _seconds(lambda: cohort._epoch(True))
    if (
        not cfg.train.compile
    ):  # the formulation before forward mode (a compiled step has no double backward)
        forward_mode = Stack.decode_with_effects
        Stack.decode_with_effects = reverse_mode_effects
        try:
            out["steps, double backward"] = _seconds(lambda: cohort._epoch(True))
        finally:
            Stack.decode_with_effects = forward_mode
    out["steps"] = _seconds(lambda: cohort._epoch(True))
    out["compiling"] = compiling + max(0.0, first - out["steps"])
    out["validation"] = _seconds(lambda: cohort._validate(folds))
    out["train rows"] = float(len(train))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="paper")
    parser.add_argument("--data", type=Path, default=None, help="default: data/<profile>")
    parser.add_argument("--rows", type=int, default=0, help="training rows to time on (0: all)")
    parser.add_argument("--heads", nargs="*", default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    profile = get_profile(args.profile)
    data = args.data or Path("data") / args.profile
    train = profile.ccwnet.train
    warmup, aligning = train.warmup_epochs, train.epochs - train.warmup_epochs
    print(
        f"ccwnet epoch ({args.profile}, {data}): {len(profile.ccwnet.seeds)} seeds, one thread; seconds"
    )
    splits = load_split(data)
    for head in args.heads or profile.ccwnet.heads:
        parts = epoch_parts(args.profile, splits, head, args.rows)
        rows = parts.pop("train rows")
        full = len(splits["train"]) / rows
        per_aligning = sum(parts[k] for k in ("references", "targets", "steps", "validation"))
        # Validation is on the whole validation split whatever --rows is: it does not scale.
        scaled = full * (per_aligning - parts["validation"]) + parts["validation"]
        total = warmup * full * parts["warm-up epoch"] + aligning * scaled + parts["compiling"]
        print(
            f"  {head:9s} "
            + ", ".join(f"{k} {v:.1f}" for k, v in parts.items())
            + f" | on {int(rows)} rows; {warmup} + {aligning} epochs on all rows: {total / 3600:.2f} h"
        )


if __name__ == "__main__":
    main()
