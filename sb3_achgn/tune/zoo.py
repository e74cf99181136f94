"""The study's starting point and its result in ``zoo_configs/achgn_dyna.yml``'s terms.

A study tunes the thresholds of the world model that the environment's zoo entry configures: the entry's
``world_model_kwargs`` (sizes, k_R, GECO's alpha and nu) are every trial's base, and ``--objective return``
trains ACHGNDyna with the entry's other hyperparameters. The best trial is written back as that entry with its
``world_model`` and ``world_model_kwargs`` replaced, so it replaces the entry as it is.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import yaml

from sb3_achgn.tune.search_space import CONSTRAINTS
from sb3_achgn.utils.paths import zoo_configs_dir

ZOO_CONFIG = zoo_configs_dir() / "achgn_dyna.yml"
"""The project's ACHGNDyna hyperparameters (rl_zoo3's format): the checkout's, or the copy an installed wheel
carries (:func:`sb3_achgn.utils.paths.zoo_configs_dir`, which raises if the installation has neither)."""

_ZOO_ONLY = ("n_timesteps", "policy", "world_model", "world_model_kwargs")
"""Keys of an entry that are not ACHGNDyna keywords tuned around (rl_zoo3's own, and the tuned model)."""


class ZooConfigError(ValueError):
    """A zoo config the tuner cannot read."""


def read_entry(env_id: str, path: Path | None) -> dict[str, Any]:
    """The entry of ``env_id`` in the rl-zoo YAML file ``path`` (anchors and merge keys resolved); {} if the file
    has none, or ``path`` is None. A path that is not a file raises: a typo must not silently drop the base."""
    if path is None:
        return {}
    if not path.is_file():
        raise ZooConfigError(f"{path}: no such zoo config (give an rl-zoo YAML file, or --zoo-config none)")
    try:
        entries = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise ZooConfigError(f"{path}: not valid YAML ({error})") from error
    entry = entries.get(env_id) if isinstance(entries, dict) else None
    if entry is None:
        return {}
    if not isinstance(entry, dict) or not isinstance(entry.get("world_model_kwargs", {}), dict):
        raise ZooConfigError(f"{path}: the entry {env_id} and its world_model_kwargs must be mappings")
    return copy.deepcopy(entry)


def tuned_keys() -> set[str]:
    return {key for c in CONSTRAINTS.values() for key in (c.switch, c.threshold)}


def base_world_model_kwargs(entry: dict[str, Any]) -> dict[str, Any]:
    """The entry's world-model keywords less the constraints' switches and thresholds, which each trial sets."""
    return {key: value for key, value in entry.get("world_model_kwargs", {}).items() if key not in tuned_keys()}


def merge_kwargs(base: dict[str, Any], tuned: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated with ``tuned``; ``geco_kwargs`` merged key by key (a tuned nu keeps the base's alpha)."""
    merged = {**base, **tuned}
    if "geco_kwargs" in base and "geco_kwargs" in tuned:
        merged["geco_kwargs"] = {**base["geco_kwargs"], **tuned["geco_kwargs"]}
    return merged


def dyna_hyperparameters(entry: dict[str, Any]) -> dict[str, Any]:
    """The entry's ACHGNDyna keywords (not its budget, policy or world model), for ``--objective return``."""
    from sb3_achgn.dyna import ACHGNDyna

    accepted = ACHGNDyna.keywords()
    hyperparameters = {key: value for key, value in entry.items() if key in accepted and key not in _ZOO_ONLY}
    written = [key for key, value in hyperparameters.items() if isinstance(value, str) and key.endswith("_kwargs")]
    if written:
        raise ZooConfigError(
            f"{', '.join(written)} written as Python strings (rl_zoo3 evaluates them); --objective return takes "
            "YAML mappings only: write them as mappings, or pass --zoo-config none"
        )
    return hyperparameters


def zoo_entry(entry: dict[str, Any], name: str, kwargs: dict[str, Any]) -> dict[str, Any]:
    """``entry`` with the tuned ``world_model`` and ``world_model_kwargs`` (merged onto the entry's base)."""
    return {**entry, "world_model": name, "world_model_kwargs": merge_kwargs(base_world_model_kwargs(entry), kwargs)}
