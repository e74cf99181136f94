"""Save and load trained world models: weights, normalization buffers, GECO state and the config that rebuilds them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch as th

from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.registry import make_world_model

FORMAT = "sb3_achgn.world_model"
FORMAT_VERSION = 1


class CheckpointMismatchError(ValueError):
    """A checkpoint for another world model or another system than the one asked for, or no checkpoint at all."""


def save_world_model(model: WorldModel, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
    """Write ``model`` to ``path`` (a torch file holding plain tensors and a config)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": model.config,
        "state_dict": {key: value.detach().cpu() for key, value in model.state_dict().items()},
        "metadata": metadata or {},
    }
    th.save(payload, path)
    return path


def load_world_model(
    path: str | Path, name: str | None = None, system: str | None = None, device: str = "cpu"
) -> WorldModel:
    """Rebuild a model saved by :func:`save_world_model`; ``name`` and ``system``, if given, must match the file."""
    try:
        payload = th.load(path, map_location=device, weights_only=True)
    except Exception as error:  # a file of another kind: pickle, archive or text
        raise CheckpointMismatchError(f"{path} is not a sb3_achgn world-model checkpoint ({error})") from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointMismatchError(f"{path} is not a sb3_achgn world-model checkpoint")
    config = payload["config"]
    if name is not None and config["name"] != name:
        raise CheckpointMismatchError(
            f"{path} holds a {config['name']!r} world model, not {name!r}; load it with name={config['name']!r} "
            f"or train a {name!r} model"
        )
    if system is not None and config["system"] != system:
        raise CheckpointMismatchError(
            f"{path} was trained on {config['system']!r}, not {system!r}: a world model is specific to one system"
        )
    if config["system"] is not None:
        model = make_world_model(config["name"], system=config["system"], **config["kwargs"])
    else:
        model = make_world_model(
            config["name"], obs_dim=config["obs_dim"], act_dim=config["act_dim"], dt=config["dt"], **config["kwargs"]
        )
    model.load_state_dict(payload["state_dict"])
    return model.to(device)
