"""``python -m sb3_achgn.train``: rl_zoo3's training script, with the Dyna agents and the seven systems known to it.

    python -m sb3_achgn.train --algo achgn_dyna --env pendulum --seed 0
    python -m sb3_achgn.train --algo achgn_dyna_crossq --env Pendulum-v1
    python -m sb3_achgn.train --algo achgn_dreamer --env pendulum
    python -m sb3_achgn.train --algo sac --env cart2pole -n 50000 --eval-freq 5000

Before handing over to rl_zoo3's own ``train()``, this module adds ``achgn_dyna`` (SAC), ``achgn_dyna_crossq``,
``achgn_dyna_tqc`` and ``achgn_dreamer`` to rl_zoo3's algorithm table (with hyperparameter samplers for
``-optimize`` where rl_zoo3 has one for the base agent: SAC and TQC; not CrossQ, not the Dreamer), translates a
short ``--env`` name (``pendulum``) to its Gymnasium id (``sb3_achgn/Pendulum-v0``, the key rl_zoo3 looks
hyperparameters up by), and, unless ``-conf`` is given, reads the hyperparameters from ``zoo_configs/<algo>.yml``
where that file exists (the checkout's top-level folder, else the copy an installed wheel carries:
:func:`zoo_configs_dir`). Every other flag is rl_zoo3's, unchanged, and models land where rl_zoo3 puts them:
``logs/<algo>/<env>_<run>/<env>.zip``, with ``/`` in the env id written as ``-``. ``python -m sb3_achgn.enjoy`` does
the same for rl_zoo3's enjoy script.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import optuna
import yaml
from rl_zoo3 import hyperparams_opt
from rl_zoo3.train import train as zoo_train
from rl_zoo3.utils import ALGOS

from sb3_achgn.dreamer import ACHGNDreamer
from sb3_achgn.dyna import ACHGNDyna, ACHGNDynaCrossQ, ACHGNDynaTQC
from sb3_achgn.envs import UnknownEnvironmentError, resolve_env_id
from sb3_achgn.utils.paths import ZooConfigsNotFoundError, zoo_configs_dir  # noqa: F401 (re-exported)

ALGO = "achgn_dyna"
"""ACHGNDyna's name in rl_zoo3's tables, and so in ``--algo`` and in the log folder."""
DYNA_ALGOS: dict[str, type] = {ALGO: ACHGNDyna, "achgn_dyna_crossq": ACHGNDynaCrossQ, "achgn_dyna_tqc": ACHGNDynaTQC}
"""Every Dyna agent by its rl_zoo3 name; the base agent's name is what follows ``achgn_dyna_`` (``sac`` alone)."""
MODEL_BASED_ALGOS: dict[str, type] = {**DYNA_ALGOS, "achgn_dreamer": ACHGNDreamer}
"""Every model-based agent of the project by its rl_zoo3 name."""


def sample_achgn_dyna_params(
    trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any]
) -> dict[str, Any]:
    """rl_zoo3's SAC search space, plus three Dyna settings: the real-data ratio, the horizon and the refit period."""
    return _with_dyna_params(trial, hyperparams_opt.sample_sac_params(trial, n_actions, n_envs, additional_args))


def sample_achgn_dyna_tqc_params(
    trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any]
) -> dict[str, Any]:
    """rl_zoo3's TQC search space (SAC's and the quantiles), plus the same three Dyna settings."""
    return _with_dyna_params(trial, hyperparams_opt.sample_tqc_params(trial, n_actions, n_envs, additional_args))


def _with_dyna_params(trial: optuna.Trial, params: dict[str, Any]) -> dict[str, Any]:
    params["real_ratio"] = trial.suggest_float("real_ratio", 0.05, 0.95)
    params["rollout_horizon"] = trial.suggest_int("rollout_horizon", 1, 5)
    params["model_train_freq"] = trial.suggest_categorical("model_train_freq", [100, 250, 1000])
    return params


def register() -> None:
    """Make the Dyna agents and the Dreamer rl_zoo3 algorithms: train, enjoy, ``-optimize`` and loading a study's trial.

    rl_zoo3 reads these module-level dicts when its scripts run, so this must happen before them; calling it
    again changes nothing. Importing :mod:`sb3_achgn` (done here) registers the seven systems with Gymnasium.
    """
    ALGOS.update(MODEL_BASED_ALGOS)
    hyperparams_opt.HYPERPARAMS_SAMPLER[ALGO] = sample_achgn_dyna_params
    hyperparams_opt.HYPERPARAMS_SAMPLER["achgn_dyna_tqc"] = sample_achgn_dyna_tqc_params
    # rl_zoo3's off-policy converter rebuilds SAC's (and TQC's) values from a study's raw ones; the Dyna keys pass
    # unchanged.
    for name in (ALGO, "achgn_dyna_tqc"):
        hyperparams_opt.HYPERPARAMS_CONVERTER[name] = hyperparams_opt.convert_offpolicy_params


def config_file(algo: str) -> Path | None:
    """``<zoo_configs_dir()>/<algo>.yml`` if the project has a file for ``algo``, else None (rl_zoo3 uses its own)."""
    path = zoo_configs_dir() / f"{algo}.yml"
    return path if path.is_file() else None


def translate_env(argv: Sequence[str]) -> list[str]:
    """``argv`` with the value of ``--env`` (``--env X`` or ``--env=X``) as a Gymnasium id where it is a short name.

    Names that are neither short names nor registered yet (an env of a ``--gym-packages`` module, which rl_zoo3
    imports later) are left for rl_zoo3 to judge.
    """
    args = list(argv)
    for i, arg in enumerate(args):
        if arg == "--env" and i + 1 < len(args):
            args[i + 1] = _env_id(args[i + 1])
        elif arg.startswith("--env="):
            args[i] = "--env=" + _env_id(arg.removeprefix("--env="))
    return args


def _env_id(name: str) -> str:
    try:
        return resolve_env_id(name)
    except UnknownEnvironmentError:
        return name


def zoo_argv(argv: Sequence[str]) -> list[str]:
    """The command line rl_zoo3's ``train()`` gets: the env translated, and our config file unless ``-conf`` is set.

    Our file is used where it lists the env, or where rl_zoo3 has no file of its own for the algorithm (the Dyna
    agents); otherwise rl_zoo3's tuned entry wins (``--algo tqc --env HalfCheetah-v4`` keeps rl_zoo3's TQC settings
    rather than our ``default``).
    """
    args = translate_env(argv)
    # Only the flags that matter here, parsed the way rl_zoo3's parser will (prefixes included); the rest is
    # rl_zoo3's business, including errors.
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("-conf", "--conf-file", default=None)
    known, _ = parser.parse_known_args(args)
    if known.conf_file is not None:
        return args
    config = config_file(known.algo)
    if config is not None:
        zoo_own = Path(hyperparams_opt.__file__).parent / "hyperparams" / f"{known.algo}.yml"
        if not zoo_own.is_file() or known.env in yaml.safe_load(config.read_text()):
            args = ["--conf-file", str(config), *args]  # first, so that it ends no list of values (--hyperparams)
    return args


@contextmanager
def command_line(args: Sequence[str]) -> Iterator[None]:
    """Run a script that reads ``sys.argv`` with ``args`` as its arguments, and restore ``sys.argv`` after."""
    saved = sys.argv
    sys.argv = [saved[0] if saved else "sb3_achgn", *args]
    try:
        yield
    finally:
        sys.argv = saved


def run_zoo_script(script: Callable[[], None], args: Sequence[str]) -> None:
    register()
    with command_line(args):
        script()


def main(argv: Sequence[str] | None = None) -> None:
    """Train with rl_zoo3: ``argv`` are rl_zoo3's ``train`` flags (default: the command line's)."""
    run_zoo_script(zoo_train, zoo_argv(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
