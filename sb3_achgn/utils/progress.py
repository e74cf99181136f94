"""Progress bars only where someone watches them."""

from __future__ import annotations

import os
import sys

PROGRESS_VARIABLE = "SB3_ACHGN_PROGRESS"
"""``1`` shows progress bars also where stderr is not a terminal (a log file, CI), ``0`` hides them everywhere."""


def show_progress() -> bool:
    """Whether to draw progress bars: on a terminal, unless ``SB3_ACHGN_PROGRESS`` says otherwise.

    Written to a file, a bar is thousands of carriage-return updates; a log wants the final lines only.
    """
    forced = os.environ.get(PROGRESS_VARIABLE, "").strip().lower()
    if forced in {"1", "true", "yes", "on"}:
        return True
    if forced in {"0", "false", "no", "off"}:
        return False
    return sys.stderr.isatty()
