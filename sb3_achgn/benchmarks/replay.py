"""``python -m sb3_achgn.benchmarks.replay``: world-model error on SAC replay data, absolute against delta decoding.

What it measures: the data ACHGNDyna's world model learns from are an agent's own episodes, not uniform random
actions. For each env, SB3's SAC (default settings, ``learning_starts`` and ``seed`` given) runs for
``--sac-steps`` steps and every finished episode is recorded in order (observations, the actions ``env.step``
received, rewards) as a :class:`TrajectoryDataset`, saved in the output folder and reused by later runs with the
same settings, so the data stay fixed. Whole episodes are split into train and test; each model (AC-HGN with its
defaults, AC-HGN in the paper's form, the residual MLP as reference) trains on 16-step windows of the training
episodes for a fixed number of gradient steps, then predicts the held-out 32-step windows open loop twice, with
``decoding = "absolute"`` (x_hat_t = d(s_t)) and ``"delta"`` (x_hat_t = x_0 + d(s_t) - d(s_0)) on the same
weights: training does not depend on it. Reported per env, model and decoding: the reconstruction error
|d(e(x)) - x| alone, the 1-step error and the 32-step open-loop error, with 95% confidence intervals over windows.

Beyond the replay data (``--whole-range-test N``, the seven systems only): the same trained models, with the
decoding they were trained with, also predict N trajectories of 32 steps that start over the system's whole range
(``generate_trajectories(..., initial_states="whole_range")``, uniform random actions). An agent's early episodes
stay near where its env resets, so these are mostly states the model never saw: the error there says whether
imagined branches from states not visited (ACHGNDyna's ``branch_starts="whole_range"``) can be right. The report
gives the share of those start states whose true energy lies above every training state's.

Actions are stored in the env's units (Pendulum-v1: [-2, 2]; the seven systems: [-1, 1]), not SAC's rescaled
[-1, 1] that ACHGNDyna feeds its model. For these symmetric boxes the two differ by a constant factor, which the
models' action normalization (mean and standard deviation of the training actions) removes.

Outputs in ``--output``: ``<env>-sac<steps>-starts<learning_starts>-seed<seed>.npz`` (the dataset) and ``.json``
(its settings and SAC's episode returns), ``results.csv``, ``per_step.csv``, ``table.md`` / ``table.json``,
``error_per_step.png``, with ``--whole-range-test`` ``whole_range.csv`` and ``whole_range_error_per_step.png``,
and the trained models under ``models/<env>_<model>.pt``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from matplotlib import colormaps
from stable_baselines3 import SAC
from tqdm.auto import tqdm

from sb3_achgn.benchmarks.common import command_line, machine_info, machine_line, publish
from sb3_achgn.benchmarks.protocol import ModelSpec, parse_model_specs
from sb3_achgn.benchmarks.rl_presets import slug
from sb3_achgn.benchmarks.supervised_results import fmt
from sb3_achgn.data import TrajectoryDataset, Windows, generate_trajectories, system_energy
from sb3_achgn.envs import get_physics_spec, make, resolve_env_id
from sb3_achgn.envs.systems import find_system
from sb3_achgn.utils.figures import subplots
from sb3_achgn.utils.paths import default_output
from sb3_achgn.utils.progress import show_progress
from sb3_achgn.utils.tables import markdown_table
from sb3_achgn.world_models import (
    TrainerConfig,
    TrainingDivergedError,
    WorldModel,
    WorldModelTrainer,
    make_world_model,
    predict,
    save_world_model,
)
from sb3_achgn.world_models.evaluation import mean_ci95, score

DECODINGS = ("absolute", "delta")
MODELS = "achgn,achgn_paper,dnn_residual"
TEST_STEPS = 32


class EpisodeRecorder(gym.Wrapper):
    """Keeps every finished episode: observations ``(L + 1, obs_dim)``, the actions ``env.step`` received
    ``(L, act_dim)`` (the env's units) and the rewards ``(L,)``; an episode still running is not kept."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.episodes: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._observations: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []
        self._rewards: list[float] = []

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(**kwargs)
        self._observations, self._actions, self._rewards = [np.array(observation, dtype=np.float64)], [], []
        return observation, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        self._actions.append(np.array(action, dtype=np.float32).reshape(self.action_space.shape))
        self._observations.append(np.array(observation, dtype=np.float64))
        self._rewards.append(float(reward))
        if terminated or truncated:
            episode = (np.stack(self._observations), np.stack(self._actions), np.array(self._rewards))
            self.episodes.append(episode)
        return observation, reward, terminated, truncated, info


def collect_sac_dataset(
    env_name: str, steps: int, seed: int, learning_starts: int = 1000, progress: bool = False
) -> tuple[TrajectoryDataset, dict[str, Any]]:
    """Run SAC for ``steps`` env steps and return its finished episodes as a dataset, and what the run did."""
    env = EpisodeRecorder(make(env_name))
    spec = find_system(env_name)
    start = time.perf_counter()
    agent = SAC("MlpPolicy", env, learning_starts=learning_starts, seed=seed, device="cpu")
    agent.learn(total_timesteps=steps, progress_bar=progress)
    seconds = time.perf_counter() - start
    lengths = sorted({len(actions) for _, actions, _ in env.episodes})
    if not lengths:
        raise ValueError(f"no episode of {env_name} finished in {steps} steps; give SAC more steps")
    if len(lengths) > 1:
        raise ValueError(f"episodes of {env_name} have different lengths {lengths}; a dataset needs equal ones")
    observations, actions, rewards = (np.stack(arrays) for arrays in zip(*env.episodes, strict=True))
    dataset = TrajectoryDataset(
        observations,
        actions,
        rewards,
        system=spec.name if spec is not None else env.unwrapped.spec.id,
        dt=float(env.unwrapped.dt),
        seed=seed,
        actions_source="given",
    )
    info = {
        "sac_seconds": seconds,
        "episode_returns": rewards.sum(1).tolist(),
        "dropped_steps": steps - rewards.size,
    }
    env.close()
    return dataset, info


def load_or_collect(
    env_name: str, steps: int, learning_starts: int, seed: int, output: Path, progress: bool
) -> tuple[TrajectoryDataset, dict[str, Any]]:
    """The saved dataset of these settings in ``output`` if there is one, else a new SAC run (saved there)."""
    settings = {"env": resolve_env_id(env_name), "sac_steps": steps, "learning_starts": learning_starts, "seed": seed}
    stem = f"{env_name.replace('/', '_')}-sac{steps}-starts{learning_starts}-seed{seed}"
    data_path, info_path = output / f"{stem}.npz", output / f"{stem}.json"
    if data_path.exists() and info_path.exists():
        info = json.loads(info_path.read_text())
        if info.get("settings") == settings:
            return TrajectoryDataset.load(data_path), {**info, "path": data_path.name, "reused": True}
    dataset, info = collect_sac_dataset(env_name, steps, seed, learning_starts, progress)
    dataset.save(data_path)
    info = {"settings": settings, **info}
    info_path.write_text(json.dumps(info, indent=2) + "\n")
    return dataset, {**info, "path": data_path.name, "reused": False}


@th.no_grad()
def reconstruction_errors(model: WorldModel, windows: Windows) -> np.ndarray:
    """``(W,)`` MAE of d(e(x)) against x over every observation of each window, in raw units."""
    model.eval()
    parameter = next(model.parameters())
    observations = th.tensor(windows.observations, dtype=parameter.dtype, device=parameter.device)
    # (W, T + 1, obs_dim) -> (W * (T + 1), 1, obs_dim): each observation encoded on its own
    flat = observations.reshape(-1, 1, observations.shape[-1])
    errors = (model.decode(model.encode(flat)) - flat[:, 0]).abs().mean(-1)
    return errors.reshape(observations.shape[:2]).mean(1).cpu().double().numpy()


def prediction_row(model: WorldModel, test: Windows) -> tuple[dict[str, Any], np.ndarray]:
    """The 1-step and the open-loop MAE of ``model`` (its current decoding) on the windows, with their 95 % CIs,
    and its MAE per predicted step."""
    predictions = predict(model, test)
    result = score(predictions, test)
    # (W, T + 1, obs_dim) -> the error of the first predicted step per window (W,)
    one_step, one_step_ci = mean_ci95(np.abs(predictions[:, 1] - test.observations[:, 1]).mean(-1))
    row = dict(one_step_mae=one_step, one_step_ci95=one_step_ci, mae=result.mae, ci95=result.ci95)
    return {**row, "n_windows": result.n_windows}, result.per_step


def decoding_rows(model: WorldModel, test: Windows) -> tuple[list[dict[str, Any]], dict[str, np.ndarray]]:
    """One row per decoding of the trained ``model`` on the test windows, and its MAE per predicted step."""
    trained_decoding = model.decoding
    reconstruction, reconstruction_ci = mean_ci95(reconstruction_errors(model, test))
    rows, per_step = [], {}
    try:
        for decoding in DECODINGS:
            model.decoding = decoding
            row, per_step[decoding] = prediction_row(model, test)
            reconstructed = dict(reconstruction_mae=reconstruction, reconstruction_ci95=reconstruction_ci)
            rows.append({"decoding": decoding, **reconstructed, **row})
    finally:
        model.decoding = trained_decoding
    return rows, per_step


def train_world_model(model_spec: ModelSpec, env_name: str, train: Windows, args: argparse.Namespace) -> dict[str, Any]:
    """Train the model on the windows for the whole budget (no early stopping); the model and what training did."""
    th.manual_seed(args.seed)  # the same initialisation seed for every model
    spec = find_system(env_name)
    name, kwargs = model_spec.name, model_spec.kwargs
    where: dict[str, Any] = {"system": spec.name} if spec is not None else {"env": make(env_name)}
    model = make_world_model(name, **where, **kwargs)
    config = TrainerConfig(
        gradient_steps=args.gradient_steps,
        batch_size=args.batch_size,
        seed=args.seed,
        patience=0,
        progress_bar=show_progress() and not args.no_progress,
    )
    trainer = WorldModelTrainer(model, config)
    start = time.perf_counter()
    try:
        steps, status = trainer.fit(train).steps, "ok"
    except TrainingDivergedError as error:  # the model holds its last good state; test that one
        tqdm.write(f"{env_name}/{model_spec.label} diverged: {error}")
        steps, status = None, "diverged"
    return dict(
        model=model,
        trained_decoding=model.decoding,
        train_seconds=time.perf_counter() - start,
        steps=steps,
        nonfinite_steps=trainer.nonfinite_steps,
        status=status,
    )


def whole_range_test(system: str, n: int, seed: int) -> TrajectoryDataset:
    """``n`` trajectories of 32 steps of one of the seven systems from states drawn over its whole range, under
    uniform random actions (seeded)."""
    return generate_trajectories(system, n, TEST_STEPS, seed=seed, initial_states="whole_range", n_threads=1)


def energy_coverage(system: str, train: TrajectoryDataset, test: TrajectoryDataset) -> dict[str, float]:
    """The range of the true energy over every training state, and the share of the test trajectories whose
    start state lies above it."""
    spec = get_physics_spec(system)
    trained = system_energy(system, *spec.obs_to_generalized(train.observations))
    starts = system_energy(system, *spec.obs_to_generalized(test.observations[:, 0]))
    highest = float(trained.max())
    return dict(train_energy_min=float(trained.min()), train_energy_max=highest, above=float(np.mean(starts > highest)))


def parse_budgets(text: str, envs: list[str]) -> dict[str, int]:
    """``--sac-steps``: one number for every env, or ``ENV=STEPS`` entries, comma-separated, one per env."""
    if "=" not in text:
        return dict.fromkeys(envs, int(text))
    given = {}
    for entry in (entry.strip() for entry in text.split(",") if entry.strip()):
        env, _, steps = entry.partition("=")
        given[resolve_env_id(env.strip())] = int(steps)
    missing = [env for env in envs if resolve_env_id(env) not in given]
    if missing:
        raise ValueError(f"--sac-steps gives no budget for {', '.join(missing)}")
    return {env: given[resolve_env_id(env)] for env in envs}


def error_plot(
    per_step: dict[tuple[str, str, str], np.ndarray], path: Path, styles: dict[str, str] | None = None
) -> Path:
    """One panel per env: MAE per predicted step, a colour per model and a line style per the key's third part
    (``styles``; default solid for delta decoding and dashed for absolute)."""
    styles = styles or {"delta": "-", "absolute": "--"}
    envs = list(dict.fromkeys(env for env, _, _ in per_step))
    models = list(dict.fromkeys(model for _, model, _ in per_step))
    figure, axes = subplots(1, len(envs), figsize=(4.6 * len(envs), 3.4), squeeze=False)
    colours = colormaps.get_cmap("tab10")
    for axis, env in zip(axes.flat, envs, strict=True):
        for i, model in enumerate(models):
            for kind, style in styles.items():
                errors = per_step[env, model, kind]
                steps = np.arange(1, len(errors) + 1)
                axis.plot(steps, errors, style, color=colours(i % 10), label=f"{model}, {kind}")
        axis.set_yscale("log")
        axis.set_title(env)
        axis.set_xlabel("predicted step")
        axis.set_ylabel("MAE (raw units)")
    axes.flat[0].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    return path


def write_csv(path: Path, lines: list[dict[str, Any]]) -> Path:
    pd.DataFrame(lines).to_csv(path, index=False)
    return path


CI95 = "±: the half-width of a normal 95 % confidence interval over the test windows (1.96 standard errors)."
"""What the ± of the error table is (:func:`sb3_achgn.world_models.evaluation.mean_ci95`), printed under it."""


def markdown_report(head: str, datasets: dict[str, dict[str, Any]], rows: list[dict[str, Any]]) -> str:
    """``head``, then a table of the datasets (a row per env) and one of the errors (a row per env, model and
    decoding), with what its ± is."""
    data = []
    for env, info in datasets.items():
        source = f"`{info['path']}`" + (" (reused)" if info["reused"] else "")
        returns = f"{info['episode_returns'][0]:.1f} / {info['episode_returns'][-1]:.1f}"
        data.append([env, source, f"{info['n_train']} / {info['n_test']}", f"{info['length']}", returns])
    columns = ["env", "dataset", "episodes (train / test)", "steps per episode", "SAC return, first / last"]
    data_table = markdown_table(pd.DataFrame(data, columns=columns), align=("left", "left", *["right"] * 3))
    errors = []
    for row in rows:
        default = " (default)" if row["decoding"] == row["trained_decoding"] else ""
        cells = [
            f"{fmt(row[key + 'mae'])} ± {fmt(row[key + 'ci95'], 2)}" for key in ("reconstruction_", "one_step_", "")
        ]
        errors.append([row["env"], row["model"], row["decoding"] + default, *cells])
    columns = ["env", "model", "decoding", "reconstruction MAE", "1-step MAE", "32-step MAE"]
    errors_table = markdown_table(pd.DataFrame(errors, columns=columns), align=("left",) * 3 + ("right",) * 3)
    return "\n".join([head, "", data_table, errors_table, CI95]) + "\n"


def beyond_report(
    rows: list[dict[str, Any]], beyond: list[dict[str, Any]], coverage: dict[str, dict[str, float]], n: int
) -> str:
    """The table of the models' errors beyond the replay data beside their errors on its test episodes, with the
    energy range of each env's training states."""
    on_replay = {(row["env"], row["model"]): row for row in rows if row["decoding"] == row["trained_decoding"]}
    cells = []
    for row in beyond:
        replayed = on_replay[row["env"], row["model"]]
        errors = [
            f"{fmt(source[key + 'mae'])} ± {fmt(source[key + 'ci95'], 2)}"
            for key in ("one_step_", "")
            for source in (replayed, row)
        ]
        cells.append([row["env"], row["model"], row["decoding"], *errors])
    columns = ["env", "model", "decoding"]
    columns += [f"{steps} MAE, {data}" for steps in ("1-step", "32-step") for data in ("replay test", "whole range")]
    table = markdown_table(pd.DataFrame(cells, columns=columns), align=("left",) * 3 + ("right",) * 4)
    energies = [
        f"- {env}: training states' energies {found['train_energy_min']:.2f} to {found['train_energy_max']:.2f} "
        f"(the system's own units); {found['above']:.0%} of the whole-range starts lie above them."
        for env, found in coverage.items()
    ]
    head = (
        f"### Beyond the replay data\n\nThe same models, each with the decoding it was trained with, on {n} "
        f"trajectories of {TEST_STEPS} steps per system from states drawn over its whole range (uniform random "
        "actions), beside their errors on the replay test episodes:"
    )
    return "\n".join([head, "", table, CI95, "", *energies]) + "\n"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sb3_achgn.benchmarks.replay", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--env", default=None, help="comma-separated short names or Gymnasium ids: Pendulum-v1,pendulum"
    )
    parser.add_argument("--sac-steps", default="6000", help="SAC steps: one number, or ENV=STEPS,ENV=STEPS per env")
    parser.add_argument("--learning-starts", type=int, default=1000, help="SAC's learning_starts")
    parser.add_argument(
        "--dataset", type=Path, action="append", default=None, help="a saved dataset instead of a SAC run (repeatable)"
    )
    parser.add_argument(
        "--models",
        default=MODELS,
        help=f"comma-separated world models, name[key=value,...] with the model's keywords (default: {MODELS})",
    )
    parser.add_argument("--gradient-steps", type=int, default=3000, help="optimizer steps per model, no early stop")
    parser.add_argument("--batch-size", type=int, default=64, help="training windows per gradient step")
    parser.add_argument("--window-steps", type=int, default=16, help="steps of the training windows")
    parser.add_argument("--window-stride", type=int, default=1, help="steps between training window starts")
    parser.add_argument("--test-fraction", type=float, default=0.3, help="fraction of episodes held out for testing")
    parser.add_argument(
        "--whole-range-test",
        type=int,
        default=0,
        metavar="N",
        help="also test on N whole-range trajectories of 32 steps per system (the seven systems; 0: off)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seeds SAC, the split, model initialisation and batches")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (default: on a terminal)")
    parser.add_argument("--output", type=Path, default=None, help="folder (default: runs/replay-<time>)")
    return parser


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = build_parser()
    args = parser.parse_args(argv)
    if (args.env is None) == (args.dataset is None):
        parser.error("give either --env (SAC runs) or --dataset (saved datasets)")
    if args.whole_range_test < 0:
        parser.error(f"--whole-range-test must be 0 (off) or a number of trajectories, got {args.whole_range_test}")
    try:
        models = parse_model_specs(args.models)
        envs = [name.strip() for name in args.env.split(",") if name.strip()] if args.env else []
        budgets = parse_budgets(args.sac_steps, envs)
    except ValueError as error:
        parser.error(str(error))
    th.set_num_threads(args.torch_threads)
    output: Path = args.output or default_output("replay")
    output.mkdir(parents=True, exist_ok=True)
    progress = show_progress() and not args.no_progress

    data: dict[str, tuple[TrajectoryDataset, dict[str, Any]]] = {}
    for env in envs:
        data[env] = load_or_collect(env, budgets[env], args.learning_starts, args.seed, output, progress)
    for path in args.dataset or []:
        dataset = TrajectoryDataset.load(path)
        data[dataset.system] = dataset, {"path": str(path), "reused": True}

    rows: list[dict[str, Any]] = []
    per_step: dict[tuple[str, str, str], np.ndarray] = {}
    datasets: dict[str, dict[str, Any]] = {}
    beyond: list[dict[str, Any]] = []
    beyond_per_step: dict[tuple[str, str, str], np.ndarray] = {}
    coverage: dict[str, dict[str, float]] = {}
    for env, (dataset, info) in data.items():
        train, test = dataset.split(args.test_fraction, args.seed)
        spec = find_system(env)
        whole_range_windows = None
        if args.whole_range_test and spec is not None:
            whole_range = whole_range_test(spec.name, args.whole_range_test, args.seed)
            coverage[env] = energy_coverage(spec.name, train, whole_range)
            whole_range_windows = whole_range.windows(TEST_STEPS)
        elif args.whole_range_test:
            tqdm.write(f"{env} is not one of the seven systems: no whole-range test for it")
        # Copies: overlapping windows are read-only views of the episodes, which torch warns about
        train_windows = train.windows(args.window_steps, args.window_stride).copy()
        test_windows = test.test_windows(steps=TEST_STEPS)
        datasets[env] = {**info, "n_train": train.n_trajectories, "n_test": test.n_trajectories}
        datasets[env] |= {"length": dataset.length, "system": dataset.system, "dt": dataset.dt}
        datasets[env]["episode_returns"] = dataset.rewards.sum(1).tolist()  # in the order SAC ran them
        for model_spec in models:
            name = model_spec.label
            run = train_world_model(model_spec, env, train_windows, args)
            model = run.pop("model")
            found, errors = decoding_rows(model, test_windows)
            for row in found:
                rows.append({"env": env, "model": name, **row, **run})
                per_step[env, name, row["decoding"]] = errors[row["decoding"]]
                if progress:
                    tqdm.write(f"{env}/{name}/{row['decoding']}: 32-step MAE {fmt(row['mae'])}")
            if whole_range_windows is not None:
                found, beyond_per_step[env, name, "whole range"] = prediction_row(model, whole_range_windows)
                beyond.append({"env": env, "model": name, "decoding": model.decoding, **found, **run})
                beyond_per_step[env, name, "replay test"] = per_step[env, name, model.decoding]
            metadata = {"benchmark": "replay", "dataset": info["path"], "seed": args.seed}
            save_world_model(model, output / "models" / f"{env.replace('/', '_')}_{slug(name)}.pt", metadata=metadata)

    machine = machine_info()
    command = command_line("sb3_achgn.benchmarks.replay", argv)
    head = (
        f"## World-model error on SAC replay data: absolute against delta decoding\n\n`{command}`\n\n"
        f"{machine_line(machine)}\n\n"
        f"Data: SB3's SAC (default settings, learning_starts {args.learning_starts}, seed {args.seed}), every finished "
        f"episode recorded; episodes split {1 - args.test_fraction:.0%} / {args.test_fraction:.0%} into train / test. "
        f"Each model trains for {args.gradient_steps} gradient steps (batch {args.batch_size}, no early stopping) on "
        f"{args.window_steps}-step windows (stride {args.window_stride}) of the training episodes, then predicts the "
        f"non-overlapping {TEST_STEPS}-step windows of the test episodes open loop with both decodings on the same "
        "weights. MAE in raw observation units, ± the 95% CI over windows; 32-step MAE: the mean over the 32 predicted "
        "steps. Reconstruction: |d(e(x)) - x| over every observation of the test windows (the same for both "
        "decodings; the MLP's decoder is exact up to rounding)."
    )
    markdown = markdown_report(head, datasets, rows)
    if beyond:
        markdown += "\n" + beyond_report(rows, beyond, coverage, args.whole_range_test)
        write_csv(output / "whole_range.csv", beyond)
        error_plot(
            beyond_per_step, output / "whole_range_error_per_step.png", {"whole range": "-", "replay test": "--"}
        )
    write_csv(output / "results.csv", rows)
    steps_csv = [
        {"env": env, "model": model, "decoding": decoding, "step": step, "mae": float(mae)}
        for (env, model, decoding), errors in per_step.items()
        for step, mae in enumerate(errors, start=1)
    ]
    write_csv(output / "per_step.csv", steps_csv)
    error_plot(per_step, output / "error_per_step.png")
    settings = {key: str(value) if isinstance(value, Path) else value for key, value in vars(args).items()}
    settings["dataset"] = [str(path) for path in args.dataset] if args.dataset else None
    report = dict(command=command, machine=machine, settings=settings, datasets=datasets, rows=rows)
    report |= dict(whole_range_rows=beyond, energy_coverage=coverage)
    report["per_step"] = {"/".join(key): errors.tolist() for key, errors in per_step.items()}
    publish(output, "table", report, markdown)
    return report


if __name__ == "__main__":
    main()
