"""The frozen expert as plain numpy: `latent(x) -> z`, `head(z) -> y`, `act(x) = head(latent(x))`.

The expert is a stable-baselines3 PPO MlpPolicy whose policy branch is a stack of Linear + tanh
layers, the last of which feeds one linear layer to the action mean. SB3 clips the Gaussian's
mean to the action bounds when acting deterministically; `head` does the same, so `act` is
exactly the deterministic action the env receives.

The latent Z that CCW-Net reads is the outputs of the hidden layers named by `latent_layers`,
side by side in layer order. The last hidden layer (the input of the action layer, the paper's
frozen latent) is always among them and always the last block, so that `head` reads it off Z.
"""

from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from aircraft.trail_env import ACTION_BOUNDS, ACTION_NAMES
from pipeline.config import ExpertConfig, latent_layer_indices
from pipeline.infra.artifacts import ArtifactError, reading

__all__ = ["Backbone"]


def _matvec(h: np.ndarray, w: np.ndarray) -> np.ndarray:
    """h @ w.T in numpy's own loops: BLAS may sum in an order that depends on threads and memory
    alignment, which made two runs' rollouts differ in the last bit of a few steps."""
    return np.einsum("bi,oi->bo", h, w, optimize=False)


class Backbone:
    """Deterministic, batched, numpy in and out (float32), picklable into worker processes."""

    def __init__(
        self,
        layers: list[tuple[np.ndarray, np.ndarray]],
        head: tuple[np.ndarray, np.ndarray],
        low: np.ndarray,
        high: np.ndarray,
        latent_layers: tuple[int, ...] = (-1,),
    ) -> None:
        """latent_layers: the hidden layers whose outputs form Z (0 = the first, -1 = the last,
        which must be among them); ValueError otherwise."""
        self.layers = [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in layers]
        self.head_weight = np.asarray(head[0], np.float32)
        self.head_bias = np.asarray(head[1], np.float32)
        self.low, self.high = np.asarray(low, np.float32), np.asarray(high, np.float32)
        self.latent_layers = latent_layer_indices(latent_layers, len(self.layers))

    @property
    def obs_dim(self) -> int:
        return self.layers[0][0].shape[1]

    @property
    def latent_dim(self) -> int:
        """Width of Z: the widths of the latent layers together."""
        return sum(self.layers[i][0].shape[0] for i in self.latent_layers)

    @property
    def action_dim(self) -> int:
        return self.head_weight.shape[0]

    def latent(self, x: np.ndarray) -> np.ndarray:
        """Z: the latent layers' outputs side by side, (B, latent_dim) for x of shape (B, obs_dim)."""
        h, blocks = np.asarray(x, np.float32), []
        for i, (w, b) in enumerate(self.layers):
            h = np.tanh(_matvec(h, w) + b)
            if i in self.latent_layers:
                blocks.append(h)
        return blocks[0] if len(blocks) == 1 else np.concatenate(blocks, axis=1)

    def head(self, z: np.ndarray) -> np.ndarray:
        """The last layer and SB3's deterministic clipping: Z (its last block) -> action Y."""
        last = np.asarray(z, np.float32)[:, -self.head_weight.shape[1] :]
        mean = _matvec(last, self.head_weight) + self.head_bias
        return np.clip(mean, self.low, self.high)

    def act(self, x: np.ndarray) -> np.ndarray:
        """The expert's deterministic action for observations x."""
        return self.head(self.latent(x))

    @classmethod
    def from_policy(cls, policy: Any, latent_layers: tuple[int, ...] = (-1,)) -> Backbone:
        """Copy the weights out of an SB3 ActorCriticPolicy (tanh MLP, separate value branch)."""
        import torch.nn as nn

        modules = list(policy.mlp_extractor.policy_net)
        linears = [m for m in modules if isinstance(m, nn.Linear)]
        acts = [m for m in modules if not isinstance(m, nn.Linear)]
        if (
            not linears
            or any(not isinstance(a, nn.Tanh) for a in acts)
            or len(acts) != len(linears)
        ):
            raise ValueError("the expert's policy branch must be Linear + Tanh layers")
        as_np = lambda t: t.detach().cpu().numpy().copy()  # noqa: E731
        layers = [(as_np(m.weight), as_np(m.bias)) for m in linears]
        head = (as_np(policy.action_net.weight), as_np(policy.action_net.bias))
        space = policy.action_space
        return cls(layers, head, space.low, space.high, latent_layers)

    @classmethod
    def load(
        cls, path: Path | str, expert: ExpertConfig, latent_layers: tuple[int, ...] = (-1,)
    ) -> Backbone:
        """The backbone of the expert saved at path (an SB3 PPO .zip) with the architecture
        of `expert` (the expert stage's recorded settings); ArtifactError if it does not fit.

        Only the policy's tensors are read (`policy.pth`, with weights_only): SB3's own loader
        unpickles the zip's metadata, which can run code from a file someone handed over.
        """
        widths = (*expert.hidden, expert.latent_dim)
        with reading(path, "expert", "expert policy") as path, zipfile.ZipFile(path) as archive:
            pth = archive.read("policy.pth")
            if not pth.startswith(b"PK\x03\x04"):  # every torch.save file is a zip archive
                raise ArtifactError(
                    path, "policy.pth: not a model file: its bytes are not a torch archive"
                )
            try:
                state = torch.load(io.BytesIO(pth), map_location="cpu", weights_only=True)
            except pickle.UnpicklingError:
                raise ArtifactError(
                    path,
                    "policy.pth: holds objects other than tensors; refused, "
                    "since loading them could run code",
                ) from None
        as_np = lambda key: state[key].numpy().astype(np.float32)  # noqa: E731
        try:
            net = "mlp_extractor.policy_net"
            layers = [
                (as_np(f"{net}.{2 * i}.weight"), as_np(f"{net}.{2 * i}.bias"))
                for i in range(len(widths))
            ]
            head = (as_np("action_net.weight"), as_np("action_net.bias"))
        except (KeyError, AttributeError, TypeError):
            raise ArtifactError(
                path, "is not a PPO policy of Linear + tanh layers", "expert"
            ) from None
        shapes = tuple(w.shape[0] for w, _ in layers)
        if shapes != widths or head[0].shape != (len(ACTION_NAMES), widths[-1]):
            raise ArtifactError(
                path, f"has layers {shapes}, but the expert stage recorded {widths}", "expert"
            )
        low, high = ACTION_BOUNDS
        return cls(
            layers,
            head,
            np.full(len(ACTION_NAMES), low),
            np.full(len(ACTION_NAMES), high),
            latent_layers,
        )
