"""Where command lines write when no ``--output`` is given."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path


def default_output(prefix: str) -> Path:
    """``runs/<prefix>-<YYYYmmdd-HHMMSS>``: a fresh folder per invocation, under the git-ignored ``runs/``."""
    return Path("runs") / f"{prefix}-{datetime.now():%Y%m%d-%H%M%S}"
