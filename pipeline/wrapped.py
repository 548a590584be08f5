"""The frozen expert's latent under a CCW-Net: x -> Z (backbone) -> s -> c -> y (CCW-Net).

`WrappedPolicy` has the backbone's interface (`latent`, `head`, `act`), so the same flight loop
flies the expert and every wrapped policy; `explain` gives, per step, the active concepts, the
concept vector lengths and the local effects Da_j behind the action.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ccwnet.model import CCWNet
from ccwnet.train import load_model
from pipeline.backbone import Backbone

__all__ = ["WrappedPolicy"]


class WrappedPolicy:
    """A CCW-Net head on the frozen backbone; numpy in and out, deterministic."""

    def __init__(self, backbone: Backbone, model: CCWNet) -> None:
        self.backbone, self.model = backbone, model.eval()
        self.latent_dim = backbone.latent_dim

    @classmethod
    def load(cls, backbone: Backbone, path: Path | str) -> WrappedPolicy:
        return cls(backbone, load_model(path)[0])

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

    def explain(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Per row: concept scores (> 0 = a pair's first concept), |c_j| and Da_j (B, J, A)."""
        z = torch.as_tensor(self.latent(x))
        out = self.model(z)
        effects = self.model.local_effects(out.s, out.y).detach().numpy()
        with torch.no_grad():
            scores = self.model.concept_scores(out.s, out.c).numpy()
            lengths = out.c.norm(dim=-1).numpy()
        return {"scores": scores, "lengths": lengths, "effects": effects}
