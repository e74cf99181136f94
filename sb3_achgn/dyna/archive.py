"""A model-based agent's archive: SB3's zip, which the base agent reads too, plus one member holding the world model.

:class:`DynaArchiveMixin` is one part of :class:`sb3_achgn.dyna.mixin.DynaMixin` and of the Dreamer. ``load`` reads
the archive in this order, so that each problem gets its own diagnosis: a damaged zip or member
(:class:`DamagedArchiveError`, naming the file and the member), an archive of another algorithm or agent, a world
model or ensemble other than the saved one (:class:`WorldModelMismatchError`, naming what differs), then SB3's own
``load``, whose keyword overrides pass through the constructor's checks (``_setup_model`` runs them).
"""

from __future__ import annotations

import io
import json
import pathlib
import zipfile
import zlib
from typing import Any

import torch as th
from stable_baselines3.common.save_util import recursive_getattr


class WorldModelMismatchError(ValueError):
    """An archive whose world model is not the one asked for, or an archive of another algorithm."""


class DamagedArchiveError(ValueError):
    """An archive that cannot be read: not a complete zip (truncated, overwritten), or a member that is corrupted."""


class DynaArchiveMixin:
    """``save`` and ``load`` of a model-based agent, Dyna or Dreamer (the world model, its optimizer, its trainer's
    state, the learned heads and the agent's model-side random generators ride along)."""

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "world_model", "world_model_trainer", "reward_head", "termination_head", "heads_optimizer",
            "imagined_buffer", "model_env", "_model_rng", "_elite_generator", "_physics_spec", "_task",
        ]  # fmt: skip

    def save(self, path: str | pathlib.Path | io.BufferedIOBase, exclude: Any = None, include: Any = None) -> None:
        """SB3's archive, which the base agent's ``load`` (``SAC.load``, ``CrossQ.load``) reads too, and the model.

        The world model, its optimizer and trainer state (the normalization's ``fitted`` flag, the refits' random
        generator, counters: :meth:`WorldModelTrainer.state_dict`), the learned heads and the generators of the
        refit windows and elites go into ``achgn_dyna_world_model.pt`` inside the zip, not among SB3's ``.pth``
        parameters: SB3's loader ignores that member, so the plain agent (rl_zoo3's ``enjoy --algo sac``, a
        deployment) can load a Dyna agent's actor and critics. With the replay buffer saved too
        (``save_replay_buffer``), a loaded agent's next refit is the one the saved agent would have made.
        """
        super().save(path, exclude=exclude, include=include)
        buffer = io.BytesIO()
        state = {name: recursive_getattr(self, name).state_dict() for name in WORLD_MODEL_STATE}
        state[TRAINER_STATE] = self.world_model_trainer.state_dict()
        state[RANDOM_STATE] = {
            "model_rng": self._model_rng.bit_generator.state,
            "elite_generator": self._elite_generator.get_state(),
        }
        th.save(state, buffer)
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

        Keyword overrides (``load(path, real_ratio=0.25)``) pass through the constructor's checks. Raises
        :class:`DamagedArchiveError` for a file that is not a complete archive or holds a corrupted member, and
        :class:`WorldModelMismatchError` for an archive of another algorithm (plain SAC, or another Dyna agent: an
        ACHGNDyna archive read by ``ACHGNDynaCrossQ``), when asked for another world model than the archive's, and
        for overrides that change the world model's shape (``ensemble_size``, ``n_elites``, ``world_model_kwargs``).
        """
        source = _zip_path(path, "r") if isinstance(path, str | pathlib.Path) else path
        data, state = _read_archive(path, source)
        if "_model_setting" not in data or state is None:
            algorithm = data.get("policy_class", {}).get(":type:", "unknown")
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
        _check_shape_overrides(path, data, kwargs)
        if not isinstance(source, pathlib.Path):
            source.seek(0)
        model = super().load(  # type: ignore[misc]
            source, env=env, device=device, **kwargs
        )
        for name in WORLD_MODEL_STATE:
            try:
                recursive_getattr(model, name).load_state_dict(state[name])
            except (KeyError, RuntimeError, ValueError) as error:
                raise WorldModelMismatchError(
                    f"{path}: the saved {name} does not fit the {data.get('world_model_name')!r} world model that the "
                    f"archive's settings rebuild ({error}); it was saved by another version of sb3-achgn: train a new "
                    "agent"
                ) from error
        trainer = state.get(TRAINER_STATE)
        if trainer is None:  # an archive from before the trainer's state was saved: its optimizer alone
            trainer = {"optimizer": state[OLD_OPTIMIZER_STATE], "normalization_fitted": model.last_refit is not None}
        try:
            model.world_model_trainer.load_state_dict(trainer)
        except (KeyError, RuntimeError, ValueError) as error:
            raise WorldModelMismatchError(
                f"{path}: the saved world-model optimizer does not fit the {data.get('world_model_name')!r} world "
                f"model that the archive's settings rebuild ({error}); train a new agent"
            ) from error
        if "model_refit_patience" not in data and "model_refit_patience" not in kwargs:
            model.model_refit_patience = None  # an archive from before the keyword: every refit at model_patience
        if RANDOM_STATE in state:
            model._model_rng.bit_generator.state = state[RANDOM_STATE]["model_rng"]
            model._elite_generator.set_state(state[RANDOM_STATE]["elite_generator"])
        return model


WORLD_MODEL_MEMBER = "achgn_dyna_world_model.pt"
"""The zip member holding the world model's state (not a ``.pth``: SB3's loader takes every ``.pth`` for its own)."""
WORLD_MODEL_STATE = ("world_model", "reward_head", "termination_head", "heads_optimizer")
"""What that member holds: the attributes whose ``state_dict`` it stores; and the two entries below."""
TRAINER_STATE = "world_model_trainer"
"""The member's entry of :meth:`WorldModelTrainer.state_dict` (what makes the next refit the same one)."""
OLD_OPTIMIZER_STATE = "world_model_trainer.optimizer"
"""Where archives written before :data:`TRAINER_STATE` kept the world model's optimizer."""
RANDOM_STATE = "random_generators"
"""The member's entry of the agent's ``_model_rng`` (refit windows, branch starts) and ``_elite_generator`` states."""
SB3_MEMBERS = ("data", "_stable_baselines3_version")
"""Members every archive of SB3's ``save`` holds."""
SHAPE_KEYWORDS = ("ensemble_size", "n_elites", "world_model_kwargs")
"""Keywords that shape the saved world model: ``load`` cannot override them."""


def _read_archive(path: Any, source: pathlib.Path | io.BufferedIOBase) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """SB3's ``data`` (as JSON: its cloudpickled values are left for SB3's ``load``) and the world-model member's
    state (None where the archive has none), or :class:`DamagedArchiveError` naming the file and the member."""
    if not isinstance(source, pathlib.Path):
        source.seek(0)
    member = None
    try:
        with zipfile.ZipFile(source) as archive:
            names = archive.namelist()
            missing = [name for name in SB3_MEMBERS if name not in names]
            if missing:
                # A truncated archive can still open as a zip: its last readable end record may be that of a member
                # (torch's .pth files are zips themselves), listing that member's contents.
                raise DamagedArchiveError(
                    f"{path} is damaged or not a saved agent: it has no {' or '.join(missing)} member, which every "
                    f"archive of SB3's save holds (its members: {', '.join(names[:5]) or 'none'}"
                    f"{', ...' if len(names) > 5 else ''}); a truncated or overwritten file? Save the agent again"
                )
            for member in names:  # zipfile's testzip, which lets a deflate error through
                try:
                    with archive.open(member) as file:
                        while file.read(1 << 20):
                            pass
                except (zipfile.BadZipFile, zlib.error) as error:
                    raise DamagedArchiveError(
                        f"{path} is damaged: its member {member!r} is corrupted ({error}); save the agent again"
                    ) from error
            member = "data"
            data = json.loads(archive.read(member))
            member = WORLD_MODEL_MEMBER
            state_bytes = archive.read(member) if member in names else None
    except (DamagedArchiveError, FileNotFoundError):
        raise
    except (zipfile.BadZipFile, EOFError, OSError) as error:
        where = f"its member {member!r}" if member is not None else "the zip"
        raise DamagedArchiveError(
            f"{path} is damaged: {where} cannot be read ({type(error).__name__}: {error}); a truncated or overwritten "
            "file? Save the agent again"
        ) from error
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DamagedArchiveError(f"{path} is damaged: its member 'data' is not SB3's JSON ({error})") from error
    if state_bytes is None:
        return data, None
    try:
        state = th.load(io.BytesIO(state_bytes), map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many kinds (UnpicklingError, RuntimeError, UnicodeDecodeError, ...)
        raise DamagedArchiveError(
            f"{path} is damaged: its member {WORLD_MODEL_MEMBER!r} (the world model) cannot be read "
            f"({type(error).__name__}); save the agent again"
        ) from error
    return data, state


def _check_shape_overrides(path: Any, data: dict[str, Any], overrides: dict[str, Any]) -> None:
    """Refuse ``load`` overrides of the keywords that shape the saved world model, saying what differs."""
    for name in SHAPE_KEYWORDS:
        if name not in overrides or name not in data:
            continue
        saved, asked = data[name], _as_json(overrides[name])
        if isinstance(saved, dict) and ":serialized:" in saved:
            continue  # not JSON: SB3 cloudpickled it; the state's shapes decide (load_state_dict)
        if name == "world_model_kwargs":
            saved, asked = saved or {}, asked or {}
        if saved != asked:
            raise WorldModelMismatchError(
                f"{path} holds a world model built with {name}={saved!r}, not {overrides[name]!r}: its saved weights "
                f"have that shape. Load it without {name}= (or with {saved!r}), or train a new agent with "
                f"{name}={overrides[name]!r}"
            )


def _as_json(value: Any) -> Any:
    """``value`` as SB3's ``data`` member holds it (tuples as lists), or itself where it is not JSON."""
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError):
        return value


def _zip_path(path: str | pathlib.Path, mode: str) -> pathlib.Path:
    """The file SB3's ``save`` writes (``.zip`` added where the name has no suffix) or ``load`` reads."""
    path = pathlib.Path(path)
    if mode == "w":
        return path if path.suffix else path.with_suffix(".zip")
    return path if path.exists() or path.suffix == ".zip" else path.with_suffix(".zip")
