"""Where command lines write when no ``--output`` is given, and where the project's rl_zoo3 configs are."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path


def default_output(prefix: str) -> Path:
    """``runs/<prefix>-<YYYYmmdd-HHMMSS>``: a fresh folder per invocation, under the git-ignored ``runs/``."""
    return Path("runs") / f"{prefix}-{datetime.now():%Y%m%d-%H%M%S}"


CHECKOUT_ZOO_CONFIGS = Path(__file__).resolve().parents[2] / "zoo_configs"
"""The project's rl_zoo3 hyperparameter files in a source checkout (an editable install): the top-level folder."""
PACKAGED_ZOO_CONFIGS = Path(__file__).resolve().parents[1] / "zoo_configs"
"""The same files as a wheel carries them, inside the package (setup.cfg maps ``zoo_configs/`` there)."""


class ZooConfigsNotFoundError(FileNotFoundError):
    """Neither a checkout's ``zoo_configs/`` nor the package's copy exists: the installation is incomplete."""


def zoo_configs_dir() -> Path:
    """The folder of the project's rl_zoo3 hyperparameter files, one per algorithm (``achgn_dyna.yml``, ``sac.yml``).

    A checkout's top-level ``zoo_configs/`` wins, so that an edit there takes effect without reinstalling; an
    installed wheel reads its packaged copy. With neither, training with rl_zoo3's defaults instead of the
    project's would be a silent change of every run: this raises :class:`ZooConfigsNotFoundError`.
    """
    # The checkout's folder counts only beside the checkout's setup.cfg: a wheel's parent is site-packages, where
    # another distribution's top-level zoo_configs/ could lie.
    if (CHECKOUT_ZOO_CONFIGS.parent / "setup.cfg").is_file() and CHECKOUT_ZOO_CONFIGS.is_dir():
        return CHECKOUT_ZOO_CONFIGS
    if PACKAGED_ZOO_CONFIGS.is_dir():
        return PACKAGED_ZOO_CONFIGS
    raise ZooConfigsNotFoundError(
        f"sb3_achgn's rl_zoo3 configs are missing: neither {CHECKOUT_ZOO_CONFIGS} (a source checkout) nor "
        f"{PACKAGED_ZOO_CONFIGS} (an installed wheel) exists. Reinstall sb3-achgn (pip install .), or pass your own "
        "file with --conf-file."
    )
