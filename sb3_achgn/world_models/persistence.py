"""Save and load trained world models: weights, normalization buffers, GECO state and the config that rebuilds them.

A :class:`~sb3_achgn.world_models.ensemble.WorldModelEnsemble` is saved the same way: its config names the members'
model and hyperparameters, its state holds the stacked members, the shared normalization and the elites.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch as th

from sb3_achgn.world_models.base import WorldModel
from sb3_achgn.world_models.ensemble import WorldModelEnsemble
from sb3_achgn.world_models.pixels import PIXEL_WORLD_MODELS, make_pixel_world_model
from sb3_achgn.world_models.registry import make_world_model

FORMAT = "sb3_achgn.world_model"
FORMAT_VERSION = 1
"""Version 1 files hold one model or an ensemble (its config's name is ``"ensemble"``)."""

_RENAMED = {"hamiltonian.": "hamiltonian_net.", "action_embedding.": "action_net."}
"""Submodules of the HGN family renamed since checkpoints were first written: old prefix -> new."""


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


def build_from_config(config: dict[str, Any]) -> WorldModel:
    """An untrained model (or ensemble) as ``config`` (a model's :attr:`~WorldModel.config`) describes it."""
    if config["name"] == WorldModelEnsemble.name:
        return WorldModelEnsemble.from_config(config)
    if config["name"] in PIXEL_WORLD_MODELS:
        return make_pixel_world_model(
            config["name"], system=config["system"], act_dim=config["act_dim"], dt=config["dt"], **config["kwargs"]
        )
    if config["system"] is not None:
        return make_world_model(config["name"], system=config["system"], **config["kwargs"])
    return make_world_model(
        config["name"], obs_dim=config["obs_dim"], act_dim=config["act_dim"], dt=config["dt"], **config["kwargs"]
    )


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
    if payload.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointMismatchError(
            f"{path} has checkpoint format {payload['format_version']}, newer than this sb3_achgn reads "
            f"({FORMAT_VERSION}); upgrade sb3_achgn"
        )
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
    model = build_from_config(config)
    _check_keys(path, config["name"], set(model.state_dict()), set(payload["state_dict"]))
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as error:  # the same names, other shapes
        raise CheckpointMismatchError(
            f"{path}'s weights do not fit the {config['name']!r} model its config rebuilds ({error}); the file was "
            "written by another version of sb3_achgn: retrain the model and save it again"
        ) from error
    return model.to(device)


def _check_keys(path: str | Path, name: str, expected: set[str], found: set[str]) -> None:
    """A clear error, naming the fix, where the file's tensors are not the rebuilt model's."""
    if expected == found:
        return
    missing, unexpected = sorted(expected - found), sorted(found - expected)

    def listed(keys: list[str]) -> str:
        return ", ".join(keys[:4]) + (f" and {len(keys) - 4} more" if len(keys) > 4 else "") if keys else "none"

    # an ensemble's keys carry a "members." prefix
    renamed = [old for old in _RENAMED if any(key.removeprefix("members.").startswith(old) for key in unexpected)]
    reason = (
        "it was written before the HGN family renamed "
        + ", ".join(f"{old[:-1]!r} to {_RENAMED[old][:-1]!r}" for old in renamed)
        + " (renaming the weights would not do: its config rebuilds with today's defaults, such as decoding='delta')"
        if renamed
        else "it was written by another version of sb3_achgn"
    )
    raise CheckpointMismatchError(
        f"{path} does not fit the {name!r} model its config rebuilds: missing {listed(missing)}; unexpected "
        f"{listed(unexpected)}. {reason[0].upper()}{reason[1:]}. Retrain the model and save it again "
        "(save_world_model)."
    )
