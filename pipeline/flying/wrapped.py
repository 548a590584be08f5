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

from ccwnet import CCWNet, Dataset, Explanation, TrainConfig, load_model
from ccwnet.explain import explain
from ccwnet.files import read_identity
from ccwnet.references import References
from pipeline.flying.backbone import Backbone
from pipeline.infra.artifacts import ArtifactError, reading
from pipeline.infra.provenance import read_record
from pipeline.tables.shared import RunKey

__all__ = ["WrappedPolicy", "load_run"]


class WrappedPolicy:
    """A CCW-Net head on the frozen backbone; numpy in and out, deterministic."""

    def __init__(
        self, backbone: Backbone, model: CCWNet, config: TrainConfig | None = None
    ) -> None:
        """ValueError if the model reads a latent of another width than the backbone gives."""
        if model.latent_dim != backbone.latent_dim:
            raise ValueError(
                f"the model reads a latent of width {model.latent_dim}, but the "
                f"backbone gives {backbone.latent_dim} (hidden layers "
                f"{backbone.latent_layers}): load the backbone with the "
                f"latent_layers its rollouts were logged with"
            )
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

        references: what the IE_j are matched against, e.g. `ccwnet.explain.final_references` of the
        training rows.
        """
        z = self.latent(x)
        data = Dataset.from_numpy(z, x, treatment, np.zeros((len(x), self.model.action_dim)))
        return explain(self.model, data, self.config, references, generator)


def load_run(data: Path, key: RunKey, path: str, backbone: Backbone) -> tuple[CCWNet, TrainConfig]:
    """The run's model, checked to be that run's (its identity against runs.parquet and the
    rollouts the stage was given) and to read the expert's latent; ArtifactError otherwise."""
    file = data / path / "model.pt"
    with reading(file, "ccwnet", "model file"):
        try:
            identity = read_identity(file)
            model, cfg = load_model(file)
        except ValueError as err:
            raise ArtifactError(file, str(err).removeprefix(f"{file}: "), "ccwnet") from None
    said = {k: identity.get(k) for k in ("head", "regime", "seed")}
    if said != key._asdict():
        raise ArtifactError(
            file,
            f"is the model of run {identity.get('run', '?')}, not {key.name} as runs.parquet says",
            "ccwnet",
        )
    rollouts = read_record(data, "rollouts")["outputs"]["rollouts.parquet"]
    if identity.get("rollouts") != rollouts:
        raise ArtifactError(file, "was trained on other rollouts than rollouts.parquet", "ccwnet")
    if model.latent_dim != backbone.latent_dim:
        raise ArtifactError(
            file,
            f"reads a latent of width {model.latent_dim}, the expert's is {backbone.latent_dim}",
            "ccwnet",
        )
    return model, cfg
