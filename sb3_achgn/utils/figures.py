"""Matplotlib figures without pyplot, for every module that draws."""

from __future__ import annotations

from typing import Any

from matplotlib.figure import Figure


def subplots(*args: Any, figsize: tuple[float, float] | None = None, **kwargs: Any) -> tuple[Figure, Any]:
    """``pyplot.subplots`` without pyplot: a Figure tied to no backend (``savefig`` works, nothing to close).

    So importing the package in a notebook does not switch it off inline plotting, and no figure stays open.
    """
    figure = Figure(figsize=figsize)
    return figure, figure.subplots(*args, **kwargs)
