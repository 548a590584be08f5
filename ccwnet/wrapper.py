"""The fitted wrapper: a trained run with all that explaining new rows needs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from ccwnet.config import TrainConfig
from ccwnet.dataset import Dataset
from ccwnet.explain import Explanation, explain, final_references, held_out_metrics
from ccwnet.files import load_model
from ccwnet.model import CCWNet
from ccwnet.references import References

__all__ = ["Wrapper"]


@dataclass(frozen=True)
class Wrapper:
    """A trained CCW-Net run: its model, its settings and its references (every complete
    training row's concept vectors through the model, and a frozen copy of its decoder), so
    that explaining or scoring new rows takes only the rows.

    Args:
        model: the trained model.
        config: the run's settings (its seed draws the Monte Carlo donors).
        references: what its explanations are matched against (see `Wrapper.of`).
    """

    model: CCWNet
    """The trained model."""
    config: TrainConfig
    """The run's settings."""
    references: References
    """The reference set (complete training rows through the model) and the frozen decoder."""

    @classmethod
    def of(cls, model: CCWNet, config: TrainConfig, train: Dataset) -> Wrapper:
        """The wrapper of a trained model, its references built from its training rows."""
        return cls(model, config, final_references(model, config, train))

    @classmethod
    def load(cls, path: Path | str, train: Dataset, device: str = "cpu") -> Wrapper:
        """The wrapper saved at path (ccwnet.save_model), against its training rows."""
        model, config = load_model(path, device)
        return cls.of(model, config, train)

    def explain(self, rows: Dataset, generator: torch.Generator | None = None) -> Explanation:
        """What the run says of each row.

        Args:
            rows: the rows to explain (their treatment and covariates say what to match).
            generator: the Monte Carlo draws' generator (None: torch's global one).

        Returns:
            Per row: the concepts, their local effects Da_j on the action and what the data
            say leaving each does (IE_j, donors matched among the training rows).
        """
        return explain(self.model, rows, self.config, self.references, generator)

    def metrics(self, rows: Dataset) -> dict:
        """How well the run does on rows.

        Args:
            rows: held-out rows.

        Returns:
            Held-out MSE, concept accuracies, alignment and overlap diagnostics, with the run's
            own seed for the Monte Carlo draws.
        """
        return held_out_metrics(self.model, self.config, rows, rows, references=self.references)
