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

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ccwnet.cohort import Cohort
    from ccwnet.config import HEADS, TrainConfig
    from ccwnet.dataset import Dataset
    from ccwnet.explain import Explanation
    from ccwnet.files import load_model, save_model
    from ccwnet.model import CCWNet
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

_WHERE = {
    "HEADS": "ccwnet.config",
    "CCWNet": "ccwnet.model",
    "Cohort": "ccwnet.cohort",
    "ConceptSpec": "ccwnet.spec",
    "Dataset": "ccwnet.dataset",
    "Explanation": "ccwnet.explain",
    "TrainConfig": "ccwnet.config",
    "Wrapper": "ccwnet.wrapper",
    "load_model": "ccwnet.files",
    "save_model": "ccwnet.files",
}
"""The module of each public name, imported when the name is first asked for: what reads the
settings alone (TrainConfig, ConceptSpec) does not load torch and the trainer."""


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'ccwnet' has no attribute {name!r}")
    value = getattr(importlib.import_module(_WHERE[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
