"""CCW-Net: causal concept wrappers for frozen policies. Domain-free: concepts arrive as names.

Wrap any differentiable policy whose latent Z you can read: give the concept pairs
(`ConceptSpec`), a `Dataset` of (Z, covariates X, treatment, action Y) per split, and a
`TrainConfig`; `Trainer(...).fit()` trains the wrapper, `explain` says per row what each concept
does to the action (Da_j) and what the data say it does (IE_j, matched against
`final_references`), and `evaluate` / `held_out_metrics` summarise that as alignment.
"""

from ccwnet.batched import Members
from ccwnet.concepts import ConceptSpec
from ccwnet.donors import Donors, build_donors
from ccwnet.mediation import (
    DIAGNOSTICS,
    Effects,
    NoOverlapError,
    References,
    ReferenceSet,
    intervene,
    interventional_effects,
)
from ccwnet.model import HEADS, CCWNet, Forward
from ccwnet.train import (
    Dataset,
    Explanation,
    TrainConfig,
    Trainer,
    cosine,
    evaluate,
    explain,
    final_references,
    held_out_metrics,
    load_model,
    read_identity,
)

__all__ = [
    "DIAGNOSTICS",
    "HEADS",
    "CCWNet",
    "ConceptSpec",
    "Dataset",
    "Donors",
    "Effects",
    "Explanation",
    "Forward",
    "Members",
    "NoOverlapError",
    "ReferenceSet",
    "References",
    "TrainConfig",
    "Trainer",
    "build_donors",
    "cosine",
    "evaluate",
    "explain",
    "final_references",
    "held_out_metrics",
    "intervene",
    "interventional_effects",
    "load_model",
    "read_identity",
]
