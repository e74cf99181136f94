"""What the project's command lines share: one override syntax.

Every command line of the project (``python -m sb3_achgn.benchmarks.supervised``, ``.rl``, ``.tune``) is a
dataclass read by `tyro <https://brentyi.github.io/tyro/>`_: each field is a flag (``gradient_steps`` ->
``--gradient-steps 500``) whose help is the docstring under the field (CleanRL's style), and a preset is a
dataclass *instance* whose values become the flags' defaults (:func:`preset_cli`). Mappings (agent keywords,
per-system budgets) are written as ``KEY=VALUE`` items, values read as Python literals (:func:`parse_assignments`).
"""

from __future__ import annotations

import argparse
import ast
import os
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import tyro

T = TypeVar("T")


def literal(text: str) -> Any:
    """A Python literal (``5``, ``0.25``, ``True``, ``None``, ``[64, 64]``, ``{'a': 1}``), else the text itself."""
    try:
        return ast.literal_eval(text.strip())
    except (ValueError, SyntaxError):
        return text.strip()


def split_top_level(text: str) -> list[str]:
    """Split on commas outside brackets, braces and parentheses: ``"sac,achgn[a=1,b=[2, 3]]"`` ->
    ``["sac", "achgn[a=1,b=[2, 3]]"]``; parts are stripped and empty ones dropped."""
    parts, depth, current = [], 0, ""
    for char in text:
        depth += (char in "[{(") - (char in "]})")
        if char == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += char
    return [part.strip() for part in [*parts, current] if part.strip()]


def parse_assignments(items: Iterable[str], what: str = "keyword") -> dict[str, Any]:
    """``["rollout_horizon=5", "net_arch=[64, 64]"]`` -> ``{"rollout_horizon": 5, "net_arch": [64, 64]}``.

    The one syntax for mappings on every command line of the project; a malformed item raises ``ValueError``
    naming it and the expected form.
    """
    result: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"cannot read the {what} {item!r}: write KEY=VALUE, e.g. gradient_steps=10")
        result[key.strip()] = literal(value)
    return result


def parse_keyword_call(spec: str, what: str, name_pattern: str = r"[A-Za-z0-9_]+") -> tuple[str, dict[str, Any] | None]:
    """``"achgn[rollout_horizon=5]"`` -> ``("achgn", {"rollout_horizon": 5})``: a name (matching ``name_pattern``)
    optionally followed by :func:`parse_assignments`' items in brackets, comma-separated; keywords None where there
    are no brackets. ``what`` names the thing in the error (``"algorithm"``, ``"model"``)."""
    match = re.fullmatch(rf"\s*({name_pattern})\s*(?:\[(.*)\])?\s*", spec, flags=re.DOTALL)
    if match is None:
        raise ValueError(f"cannot read the {what} {spec!r}: write a name, optionally with name[key=value,...]")
    name, body = match.groups()
    return name, None if body is None else parse_assignments(split_top_level(body), f"keyword of {spec!r}")


def positive_int(text: str) -> int:
    """An argparse ``type``: an integer of at least 1 (``--timesteps``, ``--jobs``), else argparse's usage error."""
    return _bounded_int(text, 1)


def nonnegative_int(text: str) -> int:
    """An argparse ``type``: an integer of at least 0 (``--learning-starts``)."""
    return _bounded_int(text, 0)


def _bounded_int(text: str, least: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"{value} is below {least}: give an integer of at least {least}")
    return value


def check_writable_folder(path: Path) -> None:
    """Raise ``ValueError`` unless ``path`` is a folder that exists and is writable, or can be made: its nearest
    existing ancestor is a writable folder. Nothing is created."""
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if existing == path and not path.is_dir():
        raise ValueError(f"{path} exists and is not a folder")
    if not existing.is_dir():
        raise ValueError(f"{path} cannot be made: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{path} cannot be written: {existing} is not writable")


def format_assignments(mapping: Mapping[str, Any]) -> list[str]:
    """The inverse of :func:`parse_assignments`, for command lines written into reports."""
    return [f"{key}={value!r}" if isinstance(value, str) else f"{key}={value}" for key, value in mapping.items()]


def preset_cli(
    cls: type[T], presets: Mapping[str, T], default: str, argv: Sequence[str] | None, prog: str, description: str
) -> tuple[str, T]:
    """Parse ``argv`` into an instance of the dataclass ``cls``, starting from the preset ``--preset`` names.

    ``--preset NAME`` is read first and picks the instance whose values are the defaults of every other flag;
    ``cls`` must have a ``preset: str`` field so that ``--help`` lists it (its value is the chosen name).
    Returns the preset's name and the parsed instance.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    first = argparse.ArgumentParser(add_help=False, prog=prog)
    first.add_argument("--preset", default=default)
    known, _ = first.parse_known_args(args)
    if known.preset not in presets:
        raise SystemExit(f"{prog}: unknown preset {known.preset!r}; choose among {', '.join(presets)}")
    parsed = tyro.cli(
        cls, default=presets[known.preset], args=args, prog=prog, description=description,
        config=(tyro.conf.OmitArgPrefixes,),
    )  # fmt: skip
    return known.preset, parsed
