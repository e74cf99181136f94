"""``python -m sb3_achgn.enjoy``: rl_zoo3's enjoy script, with ACHGNDyna and the seven systems known to it.

    python -m sb3_achgn.enjoy --algo achgn_dyna --env pendulum -f logs/ -n 1000

``python -m rl_zoo3.enjoy --gym-packages sb3_achgn`` is not enough: rl_zoo3 checks ``--algo`` against its table
before it imports the packages. Every flag is rl_zoo3's; a short ``--env`` name is translated as for training.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from rl_zoo3.enjoy import enjoy

from sb3_achgn.train import run_zoo_script, translate_env


def main(argv: Sequence[str] | None = None) -> None:
    """Watch or evaluate a trained agent: ``argv`` are rl_zoo3's ``enjoy`` flags (default: the command line's)."""
    run_zoo_script(enjoy, translate_env(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
