"""Small helpers shared across the package."""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np


def array_namespace(*arrays: Any) -> ModuleType:
    """Return ``numpy`` or ``torch``, whichever the arrays belong to.

    The physics helpers (observation layouts, rewards) are written once against the functions
    the two libraries share (``cos``, ``arctan2``, ``stack``, ``cumsum``, ``exp``, ``where`` ...),
    so numpy code and torch code (imagined rollouts, the LNN baseline) compute the same numbers.
    Torch is imported only when a tensor is passed, so the environments do not pay for it.
    """
    for array in arrays:
        if type(array).__module__.startswith("torch"):
            import torch

            return torch
    return np
