"""The command line of :func:`sb3_achgn.tune.tuner.tune`: the study's flags, then one flag per preset field.

The preset's fields are those of ``--objective``'s preset (:mod:`sb3_achgn.tune.presets`): for ``mae`` the
supervised benchmark's flags (``--gradient-steps 500``, ``--val-windows 100``, ...), for ``return`` ACHGNDyna's
budget. A field whose flag the study already has (``seed``: the preset's seed, beside the sampler's ``--seed``)
is ``--preset-<field>``. ``--objective`` and ``--preset`` are read first: their preset's values are the defaults
that ``--help`` shows.
"""

from __future__ import annotations

import argparse
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

from optuna.trial import TrialState

from sb3_achgn.benchmarks.common import command_line
from sb3_achgn.envs.systems import UnknownEnvironmentError
from sb3_achgn.tune import tuner
from sb3_achgn.tune.presets import FIELD_HELP, PRESETS, preset_fields
from sb3_achgn.tune.search_space import SearchSpace, parse_constraints
from sb3_achgn.tune.storage import StorageError
from sb3_achgn.tune.tuner import OBJECTIVES, TuneError, TuneResult, tune
from sb3_achgn.tune.zoo import ZOO_CONFIG, ZooConfigError
from sb3_achgn.utils.cli import positive_int
from sb3_achgn.utils.progress import show_progress

PROG = "python -m sb3_achgn.tune"
_FIELD = "preset_field:"
"""The prefix of the argparse ``dest`` of a preset field's flag."""


def _converter(hint: Any) -> Callable[[str], Any]:
    """The argparse ``type`` of a field annotated ``hint`` (``int``, ``float | None``, ``bool``, ``str``, a
    ``Literal`` of strings)."""
    if typing.get_origin(hint) is typing.Literal:
        choices = typing.get_args(hint)

        def choose(text: str) -> str:
            if text not in choices:
                raise argparse.ArgumentTypeError(f"{text!r} is not one of {', '.join(map(str, choices))}")
            return text

        choose.__name__ = "|".join(map(str, choices))
        return choose
    allowed = typing.get_args(hint) or (hint,)
    base = next(kind for kind in allowed if kind is not type(None))

    def convert(text: str) -> Any:
        if type(None) in allowed and text.strip().lower() == "none":
            return None
        if base is bool:
            if text.strip().lower() not in ("true", "false"):
                raise ValueError(text)
            return text.strip().lower() == "true"
        return base(text)

    convert.__name__ = base.__name__  # argparse's message: "invalid int value: 'many'"
    return convert


def _study_flags(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("--env", default="pendulum", help="a system's short name or id (return: any Gymnasium id)")
    add("--objective", choices=list(OBJECTIVES), default="mae", help="validation MAE (default) or ACHGNDyna's return")
    add("--preset", default="fast", help="mae: smoke, fast (default), cpu, paper; return: smoke, fast")
    add("--constraints", default="all", help="constraints tuned: all (default), none or e.g. poisson,action")
    add("--always-on", action="store_true", help="keep the tuned constraints on (do not tune their switches)")
    add("--tune-k-r", action="store_true", help="also tune the reconstruction threshold k_R")
    add("--tune-nu", action="store_true", help="also tune GECO's multiplier rate nu")
    add("--span", type=float, default=10.0, help="ranges are [default / span, default * span] (default 10)")
    add("--n-trials", type=positive_int, default=20, help="trials this process runs (default 20; Optuna's meaning)")
    add("--timeout", type=float, default=None, help="stop starting trials after this many seconds")
    add("--n-jobs", type=int, default=1, help="trials in parallel threads of this process (default 1)")
    add("--storage", default=None, help="journal file *.log or database URL (default: OUTPUT/study.log)")
    add("--study-name", default=None, help="an existing study resumes (default: <system>-<objective>)")
    add("--seed", type=int, default=0, help="seeds the sampler; give each worker its own (default 0)")
    add("--output", type=Path, default=None, help="folder (default: runs/tune-<time>)")
    add("--device", default="cpu", help="torch device of the trials")
    add("--zoo-config", default=str(ZOO_CONFIG), help="rl-zoo YAML whose entry for --env is every trial's base "
        "(default: the project's zoo_configs/achgn_dyna.yml, where it exists; 'none': no base)")  # fmt: skip
    add("--sampler-startup-trials", type=int, default=10, help="random trials before TPE takes over (default 10)")
    add("--pruner-startup-trials", type=int, default=5, help="trials before the pruner prunes (default 5)")
    add("--pruner-warmup-steps", type=int, default=None, help="steps of a trial before it may be pruned (default: "
        "three evaluations, i.e. 3 x eval_every gradient steps for mae, 3 for return)")  # fmt: skip
    add("--torch-threads", type=positive_int, default=1, help="torch threads (default 1)")
    add("--no-progress", action="store_true", help="no progress bar (default: one on a terminal only)")


def build_parser(objective: str = "mae", preset: str = "fast") -> argparse.ArgumentParser:
    """The tuner's flags, and one per field of ``objective``'s preset ``preset`` (its values the defaults)."""
    parser = argparse.ArgumentParser(
        prog=PROG, description=(tuner.__doc__ or "").splitlines()[0], allow_abbrev=False,
        epilog=f"The preset fields shown are --objective {objective}'s; --objective "
        f"{'return' if objective == 'mae' else 'mae'} --help lists the other's.",
    )  # fmt: skip
    _study_flags(parser)
    group = parser.add_argument_group(f"preset fields of --objective {objective} (defaults: --preset {preset})")
    taken = {option for action in parser._actions for option in action.option_strings}
    helps = FIELD_HELP[objective]
    for name, (hint, value) in preset_fields(PRESETS[objective][preset]).items():
        flag = "--" + name.replace("_", "-")
        flag = "--preset-" + name.replace("_", "-") if flag in taken else flag
        convert = _converter(hint)
        text = helps.get(name, "a field of TrainerConfig")  # a field added since FIELD_HELP was written
        group.add_argument(
            flag, dest=_FIELD + name, type=convert, default=argparse.SUPPRESS, metavar=convert.__name__.upper(),
            help=f"{text} (default: {value})",
        )  # fmt: skip
    return parser


def main(argv: list[str] | None = None) -> TuneResult:
    first = argparse.ArgumentParser(prog=PROG, add_help=False, allow_abbrev=False)
    first.add_argument("--objective", choices=list(OBJECTIVES), default="mae")
    first.add_argument("--preset", default="fast")
    known, _ = first.parse_known_args(argv)
    presets = PRESETS[known.objective]
    if known.preset not in presets:
        message = f"Unknown preset {known.preset!r} for --objective {known.objective}; valid: {', '.join(presets)}"
        argparse.ArgumentParser(prog=PROG).error(message)
    parser = build_parser(known.objective, known.preset)
    args = parser.parse_args(argv)
    overrides = {key[len(_FIELD) :]: value for key, value in vars(args).items() if key.startswith(_FIELD)}
    try:
        space = SearchSpace(
            parse_constraints(args.constraints), switches=not args.always_on, k_reconstruction=args.tune_k_r,
            nu=args.tune_nu, span=args.span,
        )  # fmt: skip
    except ValueError as error:
        parser.error(str(error))
    print(command_line("sb3_achgn.tune", argv))
    try:
        result = tune(
            args.env, objective=args.objective, preset=args.preset, overrides=overrides, space=space,
            n_trials=args.n_trials, timeout=args.timeout, n_jobs=args.n_jobs, storage=args.storage,
            study_name=args.study_name, seed=args.seed, output=args.output, device=args.device,
            progress=show_progress() and not args.no_progress, sampler_startup_trials=args.sampler_startup_trials,
            pruner_startup_trials=args.pruner_startup_trials, pruner_warmup_steps=args.pruner_warmup_steps,
            torch_threads=args.torch_threads, zoo_config=None if args.zoo_config == "none" else args.zoo_config,
        )  # fmt: skip
    except (UnknownEnvironmentError, StorageError, TuneError, ZooConfigError) as error:
        parser.error(str(error))
    failed = [trial for trial in result.trials if trial.state == TrialState.FAIL]
    if result.trials and len(failed) == len(result.trials):
        reason = failed[0].user_attrs.get("fail_reason", "see the log above")
        raise SystemExit(f"{PROG}: every trial of this run failed ({len(failed)}); the first: {reason}")
    return result
