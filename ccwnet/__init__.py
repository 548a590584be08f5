"""CCW-Net: causal concept wrappers for frozen policies. Domain-free: concepts arrive as names.

Wrap any differentiable policy whose latent Z you can read: give the concept pairs
(`ConceptSpec`), a `Dataset` of (Z, covariates X, treatment, action Y) per split, and a
`TrainConfig` per run; `Cohort(spec, configs, train, val).fit()` trains the runs (one or many,
as one stacked model), `explain` says per row what each concept does to the action (Da_j) and
what the data say it does (IE_j, matched against `final_references`), and `evaluate` /
`held_out_metrics` summarise that as alignment.
"""

from ccwnet.cohort import Cohort
from ccwnet.concepts import ConceptSpec
from ccwnet.config import TrainConfig
from ccwnet.dataset import Dataset
from ccwnet.donors import Donors, build_donors
from ccwnet.explain import (
    Explanation,
    cosine,
    evaluate,
    explain,
    final_references,
    held_out_metrics,
)
from ccwnet.files import load_model, read_identity, save_model
from ccwnet.mediation import (
    DIAGNOSTICS,
    Effects,
    NoOverlapError,
    References,
    ReferenceSet,
    intervene,
    interventional_effects,
)
from ccwnet.model import HEADS, CCWNet, Forward, Stack

__all__ = [
    "DIAGNOSTICS",
    "HEADS",
    "CCWNet",
    "Cohort",
    "ConceptSpec",
    "Dataset",
    "Donors",
    "Effects",
    "Explanation",
    "Forward",
    "NoOverlapError",
    "ReferenceSet",
    "References",
    "Stack",
    "TrainConfig",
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
    "save_model",
]
