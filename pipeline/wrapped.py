"""The frozen expert's latent under a CCW-Net: x -> Z (backbone) -> s -> c -> y (CCW-Net).

`WrappedPolicy` has the backbone's interface (`latent`, `head`, `act`), so the same flight loop
flies the expert and every wrapped policy; `explain` gives, per step, the active concepts, the
concept vector lengths, the local effects Da_j behind the action and the interventional effects
IE_j that the data say they should match.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ccwnet import CCWNet, Dataset, Explanation, References, TrainConfig, explain, load_model
from pipeline.backbone import Backbone

__all__ = ["WrappedPolicy"]


class WrappedPolicy:
    """A CCW-Net head on the frozen backbone; numpy in and out, deterministic."""

    def __init__(self, backbone: Backbone, model: CCWNet, config: TrainConfig | None = None) -> None:
        self.backbone, self.model = backbone, model.eval()
        self.config = config or TrainConfig(head=model.head_kind)

    @classmethod
    def load(cls, backbone: Backbone, path: Path | str) -> WrappedPolicy:
        return cls(backbone, *load_model(path))

    def latent(self, x: np.ndarray) -> np.ndarray:
        """The frozen expert's latent Z."""
        return self.backbone.latent(x)

    @torch.no_grad()
    def head(self, z: np.ndarray) -> np.ndarray:
        """CCW-Net's action for latent z (already in [-1, 1] through its final tanh)."""
        if torch.get_num_threads() != 1:  # one step's tiny batch: threads only contend
            torch.set_num_threads(1)
        return self.model(torch.as_tensor(np.asarray(z, np.float32))).y.numpy()

    def act(self, x: np.ndarray) -> np.ndarray:
        return self.head(self.latent(x))

    def explain(
        self,
        x: np.ndarray,
        treatment: np.ndarray,
        references: References,
        generator: torch.Generator | None = None,
    ) -> Explanation:
        """Per row of observations x with their (B, P) treatment: concepts, Da_j and IE_j.

        references: what the IE_j are matched against, e.g. `ccwnet.final_references` of the
        training rows.
        """
        z = self.latent(x)
        data = Dataset.from_numpy(z, x, treatment, np.zeros((len(x), self.model.action_dim)))
        return explain(self.model, data, self.config, references, generator)
