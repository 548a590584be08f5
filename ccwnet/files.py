"""CCW-Net model files: weights with their settings, spec, history and identity, tensors and
plain data only, so that loading one can never run code."""

from __future__ import annotations

import io
import json
import pickle
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from ccwnet.config import TrainConfig
from ccwnet.model import CCWNet
from ccwnet.spec import ConceptSpec

__all__ = ["load_model", "read_identity", "save_model"]


def save_model(
    path: Path,
    model: CCWNet,
    config: TrainConfig,
    history: list[dict[str, Any]],
    selected_epoch: int | None,
    identity: dict[str, Any] | None = None,
) -> None:
    """Weights with their config, spec, history and selected epoch (None while training), and
    `identity` (plain data saying what the model is, e.g. its run and the data it was trained
    on), written atomically.

    Everything but the tensors is plain data, so that `load_model` reads it with
    `weights_only=True`: a model file can never run code on load.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    plain = json.loads(
        json.dumps(
            {
                "config": asdict(config),
                "spec": model.spec.pairs,
                "model": model.settings,
                "history": history,
                "selected_epoch": selected_epoch,
                "identity": identity or {},
            },
            default=float,
        )
    )
    # Serialised in memory, then written by Python: a full disk or a file-size limit is the
    # OSError it is (ENOSPC, EFBIG), where torch's own file writer raises a RuntimeError
    # ("inline_container.cc ... unexpected pos", "basic_ios::clear: iostream error").
    buffer = io.BytesIO()
    torch.save({**plain, "state_dict": model.state_dict()}, buffer)
    try:
        with open(tmp, "wb") as f:
            f.write(buffer.getbuffer())
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


_ARCHIVE_MAGIC = b"PK\x03\x04"
"""How every file torch.save writes begins (a zip archive)."""


def _load(path: Path | str, device: str = "cpu") -> dict[str, Any]:
    """A file saved by save_model: tensors and plain data only (weights_only), or ValueError
    saying which: no torch archive at all, an archive that could run code, a damaged one."""
    with open(path, "rb") as f:
        if f.read(len(_ARCHIVE_MAGIC)) != _ARCHIVE_MAGIC:
            raise ValueError(f"{path}: not a model file: its bytes are not a torch archive")
    try:
        saved = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as err:
        if "GLOBAL" in str(err):  # weights_only met a class or function to import
            raise ValueError(
                f"{path}: holds objects other than tensors and plain data; refused, "
                f"since loading them could run code"
            ) from None
        raise ValueError(
            f"{path}: not a complete model file (its archive does not unpickle)"
        ) from None
    except Exception as err:  # a damaged file fails in torch's own way
        raise ValueError(f"{path}: not a complete model file ({type(err).__name__})") from None
    if not isinstance(saved, dict):
        raise ValueError(f"{path}: not a CCW-Net model saved by save_model")
    return saved


def read_identity(path: Path | str) -> dict[str, Any]:
    """The identity a model file was saved with (see save_model); {} if none."""
    identity = _load(path).get("identity", {})
    return identity if isinstance(identity, dict) else {}


def load_model(path: Path | str, device: str = "cpu") -> tuple[CCWNet, TrainConfig]:
    """A CCWNet saved by save_model, in eval mode, with its TrainConfig (ValueError if the
    file is damaged, not a model, or holds anything that loading could execute)."""
    saved = _load(path, device)
    try:
        cfg = TrainConfig(
            **{k: tuple(v) if k == "hidden" else v for k, v in saved["config"].items()}
        )
        settings = {**saved["model"], "hidden": tuple(saved["model"]["hidden"])}
        model = CCWNet(spec=ConceptSpec(pairs=saved["spec"]), **settings)
        model.load_state_dict(saved["state_dict"])
    except (KeyError, TypeError, RuntimeError, ValueError) as err:
        raise ValueError(
            f"{path}: not a CCW-Net model saved by save_model ({type(err).__name__})"
        ) from None
    return model.to(device).eval(), cfg
