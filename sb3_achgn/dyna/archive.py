"""A Dyna agent's archive: SB3's zip, which the base agent reads too, plus one member holding the world model.

:class:`DynaArchiveMixin` is one part of :class:`sb3_achgn.dyna.mixin.DynaMixin`.
"""

from __future__ import annotations

import io
import json
import pathlib
import zipfile
from typing import Any

import torch as th
from stable_baselines3.common.save_util import recursive_getattr


class WorldModelMismatchError(ValueError):
    """An archive whose world model is not the one asked for, or an archive of another algorithm."""


class DynaArchiveMixin:
    """``save`` and ``load`` of a model-based agent, Dyna or Dreamer (the world model, its optimizer and the learned
    heads ride along)."""

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "world_model", "world_model_trainer", "reward_head", "termination_head", "heads_optimizer",
            "imagined_buffer", "model_env", "_model_rng", "_elite_generator", "_physics_spec", "_task",
        ]  # fmt: skip

    def save(self, path: str | pathlib.Path | io.BufferedIOBase, exclude: Any = None, include: Any = None) -> None:
        """SB3's archive, which the base agent's ``load`` (``SAC.load``, ``CrossQ.load``) reads too, and the model.

        The world model, its optimizer and the learned heads go into ``achgn_dyna_world_model.pt`` inside the zip,
        not among SB3's ``.pth`` parameters: SB3's loader ignores that member, so the plain agent (rl_zoo3's
        ``enjoy --algo sac``, a deployment) can load a Dyna agent's actor and critics.
        """
        super().save(path, exclude=exclude, include=include)
        buffer = io.BytesIO()
        th.save({name: recursive_getattr(self, name).state_dict() for name in WORLD_MODEL_STATE}, buffer)
        target = _zip_path(path, "w") if isinstance(path, str | pathlib.Path) else path
        if not isinstance(target, pathlib.Path):
            target.seek(0)
        with zipfile.ZipFile(target, "a") as archive:
            archive.writestr(WORLD_MODEL_MEMBER, buffer.getvalue())

    @classmethod
    def load(  # type: ignore[override]
        cls, path: str | pathlib.Path | io.BufferedIOBase, env: Any = None, device: th.device | str = "auto", **kwargs
    ) -> Any:
        """SB3's ``load``, with its world model rebuilt from the archive alone (``env`` is optional).

        Raises :class:`WorldModelMismatchError` for an archive of another algorithm (plain SAC, or another Dyna
        agent: an ACHGNDyna archive read by ``ACHGNDynaCrossQ``) and when asked for another world model than the
        archive's.
        """
        source = _zip_path(path, "r") if isinstance(path, str | pathlib.Path) else path
        if not isinstance(source, pathlib.Path):
            source.seek(0)
        with zipfile.ZipFile(source) as archive:
            names = archive.namelist()
            state_bytes = archive.read(WORLD_MODEL_MEMBER) if WORLD_MODEL_MEMBER in names else None
            # SB3's "data" member, as JSON only (its cloudpickled values are left for `super().load` to read)
            data = json.loads(archive.read("data")) if "data" in names else {}
        if "_model_setting" not in data or state_bytes is None:
            algorithm = data.get("policy_class", {}).get(":type:", "unknown") if data else "no data"
            raise WorldModelMismatchError(
                f"{path} is not an archive of a model-based agent (ACHGNDyna*, ACHGNDreamer: it holds no world "
                f"model; policy: {algorithm}): load it with its own class (stable_baselines3.SAC.load, "
                f"sb3_contrib.CrossQ.load, ...), or train a {cls.__name__}"
            )
        saved_by = data.get("dyna_agent", "ACHGNDyna")  # archives from before the mixin are ACHGNDyna's
        if saved_by != cls.__name__:
            raise WorldModelMismatchError(
                f"{path} was saved by {saved_by}, not {cls.__name__}: load it with {saved_by}.load (its actor and "
                "critics are another agent's)"
            )
        asked = kwargs.pop("world_model", None)
        if asked is not None:
            name = asked if isinstance(asked, str) else asked.__name__
            if data.get("world_model_name") != name:
                raise WorldModelMismatchError(
                    f"{path} holds a {cls.__name__} with world model {data.get('world_model_name')!r}, not {name!r}; "
                    "load it without world_model= (or with the same one), or train a new agent"
                )
        if not isinstance(source, pathlib.Path):
            source.seek(0)
        model = super().load(  # type: ignore[misc]
            source, env=env, device=device, **kwargs
        )
        state = th.load(io.BytesIO(state_bytes), map_location=model.device, weights_only=True)
        for name in WORLD_MODEL_STATE:
            try:
                recursive_getattr(model, name).load_state_dict(state[name])
            except (KeyError, RuntimeError, ValueError) as error:
                raise WorldModelMismatchError(
                    f"{path}: the saved {name} does not fit the {data.get('world_model_name')!r} world model its "
                    f"settings rebuild ({error}); it was saved by another version of sb3-achgn: train a new agent"
                ) from error
        return model


WORLD_MODEL_MEMBER = "achgn_dyna_world_model.pt"
"""The zip member holding the world model's state (not a ``.pth``: SB3's loader takes every ``.pth`` for its own)."""
WORLD_MODEL_STATE = (
    "world_model",
    "world_model_trainer.optimizer",
    "reward_head",
    "termination_head",
    "heads_optimizer",
)
"""What that member holds: the attributes whose ``state_dict`` it stores."""


def _zip_path(path: str | pathlib.Path, mode: str) -> pathlib.Path:
    """The file SB3's ``save`` writes (``.zip`` added where the name has no suffix) or ``load`` reads."""
    path = pathlib.Path(path)
    if mode == "w":
        return path if path.suffix else path.with_suffix(".zip")
    return path if path.exists() or path.suffix == ".zip" else path.with_suffix(".zip")
