"""What each stage leaves in a data folder, from the settings it ran with: the files its record
must list, and so what `make verify` holds the record and the folder to (paths relative to the
data folder; a stage's record itself is not among them)."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

from ccwnet.config import checkpoint_name
from pipeline.config import CCWNetConfig, Profile
from pipeline.tables.shared import RunKey

__all__ = ["FIGURES", "Declared", "declared", "warmup_checkpoints", "warmup_folder"]

FIGURES = {
    "alignment.png": "Causal alignment per concept, before (baseline) and after (causal) the causal loss",
    "deltas.png": "Change in MSE, alignment and concept accuracy due to the causal loss",
    "training.png": "Training curves of alignment, MSE and both accuracies, warm-up marked",
    "phi_mu.png": "Interaction share φ_μ per head and regime",
    "track.png": "3-D track of both aircraft, the chase coloured by its active concepts",
    "timeline.png": "The same flight over time: geometry and cone, concept scores, alignment",
    "h5.png": "H5: explanations against interventions flown in closed loop, per head and regime",
    "h6.png": "H6: explanations against the expert's own counterfactuals, per concept, baseline beside causal",
}
"""The report's figures (report/<name>) and their captions."""

_DRAWN_WHEN_FLOWN = frozenset({"h5.png", "h6.png"})
"""Figures drawn only when their data exist (H5's: when any intervention case was flown; H6's:
when any concept counterfactual was made)."""

_FIXED = {
    "expert": ("expert/policy.zip", "expert/training.parquet", "expert/eval.parquet"),
    "rollouts": ("rollouts.parquet",),
    "labels": ("labels.parquet", "label_balance.parquet"),
    "donors": ("donors/donors.parquet", "donors/overlap.parquet", "donors/inputs.json"),
    "ccwnet": ("ccwnet/runs.parquet",),
    "evaluate": (
        "eval/cf_explained.parquet",
        "eval/cf_sensitivity.parquet",
        "eval/closed_loop.parquet",
        "eval/counterfactuals.parquet",
        "eval/flights.parquet",
        "eval/interventions.parquet",
        "eval/metrics.parquet",
    ),
    "report": (
        "report/REPORT.md",
        "report/summary.parquet",
        *(f"report/{name}" for name in FIGURES if name not in _DRAWN_WHEN_FLOWN),
    ),
}


@dataclass(frozen=True)
class Declared:
    """The files a stage leaves: each of `required`, and any of `optional`."""

    required: frozenset[str]
    optional: frozenset[str] = frozenset()

    @property
    def allowed(self) -> frozenset[str]:
        return self.required | self.optional


def warmup_folder(head: str, seed: int) -> str:
    """Where a head's and seed's warm-up checkpoints go, relative to ccwnet/."""
    return f"warmup/{head}-s{seed}/checkpoints"


def warmup_checkpoints(cfg: CCWNetConfig, head: str, seed: int) -> list[str]:
    """A head's and seed's warm-up checkpoints, relative to ccwnet/: those its epochs save, and
    the warm-up's last, from which both regimes go on."""
    train = cfg.run_config(head, seed, 0.0)
    epochs = sorted({e for e in train.checkpoint_epochs if e <= train.warmup_epochs})
    epochs = sorted({*epochs, train.warmup_epochs})
    return [f"{warmup_folder(head, seed)}/{checkpoint_name(e)}" for e in epochs]


def _ccwnet(cfg: CCWNetConfig) -> list[str]:
    files = []
    for head, seed in product(cfg.heads, cfg.seeds):
        files += [f"ccwnet/{rel}" for rel in warmup_checkpoints(cfg, head, seed)]
        for regime, lam in cfg.regimes.items():
            train, run = cfg.run_config(head, seed, lam), RunKey(head, regime, seed).name
            files += [f"ccwnet/{run}/{name}" for name in ("model.pt", "history.parquet")]
            files.append(f"ccwnet/{run}/config.json")
            files += [
                f"ccwnet/{run}/checkpoints/{checkpoint_name(e)}"
                for e in train.checkpoint_epochs
                if e > train.warmup_epochs
            ]
    return files


def declared(profile: Profile, stage: str) -> Declared:
    """The files `stage` leaves when it runs with `profile` (its recorded, resolved settings)."""
    files = list(_FIXED[stage])
    if stage == "ccwnet":
        files += _ccwnet(profile.ccwnet)
    optional = {f"report/{name}" for name in _DRAWN_WHEN_FLOWN} if stage == "report" else set()
    return Declared(frozenset(files), frozenset(optional))
