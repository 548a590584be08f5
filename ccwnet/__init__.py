"""CCW-Net: causal concept wrappers for frozen policies. Domain-free: concepts arrive as names.

Wrap any differentiable policy whose latent Z you can read: name the concept pairs
(`ConceptSpec`), give a `Dataset` of (Z, covariates X, treatment, action Y) per split and a
`TrainConfig` per run; `Cohort(spec, configs, train, val).fit()` trains the runs (one or many,
as one stacked model), and `cohort.wrapper(m)` is run m fitted: `wrapper.explain(rows)` says
per row what each concept does to the action (Da_j) and what the data say it does (IE_j),
`wrapper.metrics(rows)` sums that up as alignment beside the imitation error and the concept
accuracies. `save_model` / `Wrapper.load` keep a run. examples/wrap_a_policy.py shows it all;
the parts (matching, mediation, donors, the stacked model) are in the submodules.
"""

from ccwnet.cohort import Cohort
from ccwnet.config import TrainConfig
from ccwnet.dataset import Dataset
from ccwnet.explain import Explanation
from ccwnet.files import load_model, save_model
from ccwnet.model import HEADS, CCWNet
from ccwnet.spec import ConceptSpec
from ccwnet.wrapper import Wrapper

__all__ = [
    "HEADS",
    "CCWNet",
    "Cohort",
    "ConceptSpec",
    "Dataset",
    "Explanation",
    "TrainConfig",
    "Wrapper",
    "load_model",
    "save_model",
]
