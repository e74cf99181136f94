"""``python -m sb3_achgn.benchmarks.pixels``: the world models of rendered frames, on the pendulum and the cartpole.

What it measures (docs/world_models.md, "From pixels"), for every system and pixel model, on held-out trajectories:

- the **32-step pixel MSE**: from k seed frames and the actions alone, 32 frames predicted open loop; the squared
  error per pixel and channel (frames in [0, 1]), averaged over the 32 frames, with a 95% confidence interval over
  test windows. The ``last_frame`` row predicts the last seed frame throughout: a model that learned no motion.
- a **linear probe** of the true state from the latent: ridge regression from the encoded seed state to the
  system's observation vector at the last seed frame (cos/sin of the angles, cart position, velocities), fitted on
  the training windows; R^2 on the test windows, separately for the positions, the velocities, and the positions'
  rates of change over the last seed step (the motion a latent that embeds angles on a circle can show linearly).
- the **energy rank correlation** rho (Spearman) between the learned H at the encoded seed states and the true energy
  of those states (Hamiltonian models only; -1 is as good as +1: H is defined up to sign and offset).
- a figure of the predicted frames beside the true ones over the 32 steps, and the pixel MSE per predicted step.

Every model of a system trains on the same frames, for the same gradient steps, from the same seed, early-stopped
on validation trajectories; wall-clock per gradient step is recorded. Outputs in ``--output``: ``results.csv``,
``per_step.csv``, ``pixels.md`` / ``pixels.json``, ``frames_<system>.png``, ``pixel_mse_per_step.png``. With
``--seeds 0,1,2`` each seed's run goes into ``<output>/seed<N>`` and their summary over seeds
(:mod:`sb3_achgn.benchmarks.pixel_seeds`) into ``<output>``.
"""

from __future__ import annotations

import argparse
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch as th
from scipy import stats
from tqdm.auto import tqdm

from sb3_achgn.benchmarks.common import command_line, machine_info, machine_line, publish
from sb3_achgn.benchmarks.pixel_probes import (
    PROBE_COLUMNS,
    PROBE_STRIDE,
    TEST_SEED_OFFSET,
    VALIDATION_SHARE,
    benchmark_trajectories,
    probe_scores,
    probe_target_sets,
    ridge_fit,
)
from sb3_achgn.benchmarks.pixel_seeds import PER_STEP, RUN_REPORT, STATIC, combine
from sb3_achgn.data import TrajectoryDataset, Windows, system_energy
from sb3_achgn.data.render import VIEW_MARGIN
from sb3_achgn.envs import get_physics_spec
from sb3_achgn.envs.registration import parse_systems
from sb3_achgn.utils.figures import subplots
from sb3_achgn.utils.paths import default_output
from sb3_achgn.utils.progress import show_progress
from sb3_achgn.utils.tables import markdown_table
from sb3_achgn.world_models import WorldModelTrainer, save_world_model
from sb3_achgn.world_models.evaluation import mean_ci95, predict
from sb3_achgn.world_models.pixels import ENCODERS, PIXEL_WORLD_MODELS, make_pixel_world_model, pixel_windows

PROG = "python -m sb3_achgn.benchmarks.pixels"
PREDICTED_STEPS = 32
"""Frames predicted open loop after the seed (the paper's test windows are 32 steps)."""
CART_DRIFT = 0.5
"""Metres of view beyond the cart's initial range (``cart_range``), for its drift under the random pushes."""


@dataclass
class PixelProtocol:
    """Data, model and training settings of the pixel benchmark; each is a flag (``--gradient-steps 500``)."""

    frame_size: int = 32
    """Frames of S x S pixels (32: the CPU option; 64 costs 3.6x per step)."""
    n_train: int = 160
    """Training trajectories (a tenth of them held out for validation)."""
    n_test: int = 48
    """Test trajectories (one 34-step test window each; the probe reads every 4th state)."""
    length: int = 64
    """Steps per trajectory."""
    cart_range: float = 0.5
    """Half-width (m) of the cart's initial positions; the view is wide enough for the cart to drift 0.5 m further."""
    n_encoder_frames: int = 3
    """Seed frames k."""
    latent_dim: int = 4
    """n: every model's latent state has 2n numbers."""
    encoder: str = "stacked"
    """Every model's encoder: ``stacked`` (HGN's, the k frames as channels) or ``per_frame`` (positions from each
    frame, momenta from their differences; see :class:`~sb3_achgn.world_models.pixels.PixelWorldModel`)."""
    window_steps: int = 12
    """Steps of a training window."""
    window_stride: int = 4
    """Steps between the starts of training windows."""
    gradient_steps: int = 6000
    batch_size: int = 16
    eval_every: int = 250
    patience: int = 4
    seed: int = 0


def _extent(system: str, cart_range: float) -> float:
    """Half-height (m) of the view: the chain's reach, the renderer's margin, the cart's range and its drift."""
    spec = get_physics_spec(system)
    return len(spec.link_coordinates) + VIEW_MARGIN + (cart_range + CART_DRIFT if spec.has_cart else 0.0)


def make_pixel_data(system: str, protocol: PixelProtocol, n: int, seed: int) -> TrajectoryDataset:
    """``n`` rendered trajectories from whole-range initial states (cart positions within ``cart_range``)."""
    return benchmark_trajectories(
        system,
        n,
        protocol.length,
        seed,
        protocol.cart_range,
        render=protocol.frame_size,
        render_extent=_extent(system, protocol.cart_range),
    )


def torch_settings() -> None:
    """One torch thread, and denormal floats flushed: a decoder fitted to dark frames runs 4.7x slower per step on
    them on a CPU."""
    th.set_num_threads(1)
    th.set_flush_denormal(True)


@th.no_grad()
def encode_windows(model: Any, windows: Windows) -> np.ndarray:
    """The latent states ``(W, 2n)`` a pixel model encodes from the seed frames of ``windows``."""
    model.eval()
    return np.concatenate(
        [
            model.encode(th.as_tensor(windows.observations[start : start + 256, : model.n_encoder_frames])).numpy()
            for start in range(0, len(windows), 256)
        ]
    )


@dataclass
class SystemData:
    """One system's windows in a run: training, validation and test windows of frames, the windows the probe reads
    on the test trajectories, and the probe's targets on the training and on those windows."""

    train: Windows
    val: Windows
    test: Windows
    probe_test: Windows
    probe_train_y: np.ndarray
    probe_test_y: np.ndarray


def system_data(system: str, protocol: PixelProtocol) -> SystemData:
    """The frames and probe targets of ``system`` that a run with ``protocol`` trains and scores on."""
    k, steps = protocol.n_encoder_frames, protocol.window_steps
    test_steps = k - 1 + PREDICTED_STEPS
    data = make_pixel_data(system, protocol, protocol.n_train, protocol.seed)
    test_data = make_pixel_data(system, protocol, protocol.n_test, protocol.seed + TEST_SEED_OFFSET)
    train_data, val_data = data.split(VALIDATION_SHARE, protocol.seed)
    probe_train_y, probe_test_y = probe_target_sets(train_data, test_data, steps, protocol.window_stride, k)
    return SystemData(
        train=pixel_windows(train_data.windows(steps, protocol.window_stride)),
        val=pixel_windows(val_data.windows(steps, steps)),
        test=pixel_windows(test_data.windows(test_steps, test_steps)),
        # The probe and the energy correlation read the seeds of short windows every few steps of the test data.
        probe_test=pixel_windows(test_data.windows(k, PROBE_STRIDE)),
        probe_train_y=probe_train_y,
        probe_test_y=probe_test_y,
    )


def probe_model(system: str, model: Any, data: SystemData) -> tuple[dict[str, float], np.ndarray]:
    """The probe's scores (:data:`PROBE_COLUMNS`) of a trained model's latent, and its latents of the probe's test
    windows."""
    test_latents = encode_windows(model, data.probe_test)
    probed = ridge_fit(encode_windows(model, data.train), data.probe_train_y, test_latents)
    return probe_scores(system, probed, data.probe_test_y), test_latents


def model_file(output: Path, system: str, entry: str) -> Path:
    """Where a run in ``output`` saves the model of a ``--models`` entry on ``system``."""
    return output / "models" / f"{system}_{entry.replace(':', '-')}.pt"


def model_and_encoder(entry: str, protocol: PixelProtocol) -> tuple[str, str]:
    """A ``--models`` entry, ``name`` or ``name:encoder`` (one model with its own encoder beside the protocol's), ->
    the pixel model's name and its encoder."""
    name, _, encoder = entry.partition(":")
    return name, encoder or protocol.encoder


def run_system(system: str, models: list[str], protocol: PixelProtocol, output: Path, progress: bool) -> dict:
    """Train and score every model on one system; returns rows, per-step errors and the frames for the figure."""
    torch_settings()
    spec = get_physics_spec(system)
    k = protocol.n_encoder_frames
    data = system_data(system, protocol)
    train, val, test = data.train, data.val, data.test
    q, q_dot = spec.obs_to_generalized(data.probe_test_y[:, : spec.obs_dim])
    energy = system_energy(system, q, q_dot)
    target = test.observations[:, k:]
    rows, per_step, predictions = [], {}, {}

    static = np.repeat(test.observations[:, k - 1 : k], PREDICTED_STEPS, 1)
    errors = ((static - target) ** 2).mean(-1)  # (W, 32)
    mse, ci = mean_ci95(errors.mean(1))
    rows.append(dict(system=system, model=STATIC, pixel_mse=mse, ci95=ci, n_windows=len(test)))
    per_step[STATIC] = errors.mean(0)
    for entry in models:
        name, encoder = model_and_encoder(entry, protocol)
        th.manual_seed(protocol.seed)
        model = make_pixel_world_model(
            name, system=system, frame_size=protocol.frame_size, n_encoder_frames=k, latent_dim=protocol.latent_dim,
            encoder=encoder,
        )  # fmt: skip
        trainer = WorldModelTrainer(
            model,
            gradient_steps=protocol.gradient_steps,
            batch_size=protocol.batch_size,
            eval_every=protocol.eval_every,
            patience=protocol.patience,
            seed=protocol.seed,
            progress_bar=progress,
        )
        result = trainer.fit(train, val)
        save_world_model(
            model, model_file(output, system, entry), metadata={"protocol": asdict(protocol), "encoder": encoder}
        )
        predicted = predict(model, test, batch_size=64)
        errors = ((predicted[:, k:] - target) ** 2).mean(-1)
        mse, ci = mean_ci95(errors.mean(1))
        scores, test_latents = probe_model(system, model, data)
        rho = float("nan")
        if model.hamiltonian_net is not None:
            with th.no_grad():
                h = model.hamiltonian(th.as_tensor(test_latents)).numpy()
            rho = float(stats.spearmanr(h, energy).statistic)
        rows.append(
            dict(
                system=system,
                model=entry,
                pixel_mse=mse,
                ci95=ci,
                n_windows=len(test),
                **scores,
                energy_rho=rho,
                best_step=result.best_step,
                steps=result.steps,
                nonfinite_steps=result.nonfinite_steps,
                train_s=result.wall_clock_s,
                ms_per_step=1e3 * result.wall_clock_s / max(result.steps, 1),
            )
        )
        per_step[entry] = errors.mean(0)
        predictions[entry] = predicted[0]
    return {"rows": rows, "per_step": per_step, "predictions": predictions, "truth": test.observations[0]}


def frames_figure(system: str, result: dict, protocol: PixelProtocol, path: Path, every: int = 4) -> None:
    """True frames and each model's predictions of the first test window, every ``every`` steps over 32."""
    k, size = protocol.n_encoder_frames, protocol.frame_size
    columns = list(range(k - 1, k + PREDICTED_STEPS, every))
    names = ["true", *result["predictions"]]
    figure, axes = subplots(len(names), len(columns), figsize=(1.1 * len(columns), 1.2 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        frames = result["truth"] if name == "true" else result["predictions"][name]
        for column, t in enumerate(columns):
            axis = axes[row, column]
            axis.imshow(np.clip(frames[t].reshape(size, size, 3), 0.0, 1.0), interpolation="nearest")
            axis.set_xticks([]), axis.set_yticks([])
            if row == 0:
                axis.set_title(f"t+{t - k + 1}", fontsize=8)
            if column == 0:
                axis.set_ylabel(name, fontsize=8)
    figure.suptitle(f"{system}: open-loop frames from {k} seed frames", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def per_step_figure(per_step: pd.DataFrame, path: Path) -> None:
    systems = list(per_step["system"].unique())
    figure, axes = subplots(1, len(systems), figsize=(4.5 * len(systems), 3.2), squeeze=False)
    for axis, system in zip(axes[0], systems, strict=True):
        for name, group in per_step[per_step["system"] == system].groupby("model", sort=False):
            axis.plot(group["step"], group["pixel_mse"], label=name)
        axis.set_title(system), axis.set_xlabel("predicted step"), axis.set_ylabel("pixel MSE")
        axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def markdown(table: pd.DataFrame, protocol: PixelProtocol, command: str, machine: dict[str, Any]) -> str:
    shown = table.copy()
    for column in ("pixel_mse", "ci95"):
        shown[column] = shown[column].map(lambda value: f"{value:.5f}")
    shown["pixel MSE (32 steps)"] = shown.pop("pixel_mse") + " ± " + shown.pop("ci95")
    for column in (*PROBE_COLUMNS, "energy_rho"):
        shown[column] = shown[column].map(lambda value: "" if pd.isna(value) else f"{value:.3f}")
    shown["ms_per_step"] = shown["ms_per_step"].map(lambda value: "" if pd.isna(value) else f"{value:.0f}")
    columns = ["system", "model", "pixel MSE (32 steps)", *PROBE_COLUMNS, "energy_rho", "best_step", "ms_per_step"]
    shown["best_step"] = shown["best_step"].map(lambda value: "" if pd.isna(value) else f"{int(value)}")
    return (
        "# World models from pixels\n\n"
        f"`{command}`\n\n"
        f"{protocol.frame_size} x {protocol.frame_size} RGB frames; {protocol.n_encoder_frames} seed frames, "
        f"{PREDICTED_STEPS} predicted; {protocol.n_train} training and {protocol.n_test} test trajectories of "
        f"{protocol.length} steps from whole-range initial states; {protocol.gradient_steps} gradient steps "
        f"(batch {protocol.batch_size}, windows of {protocol.window_steps} steps), {protocol.encoder} encoder, "
        f"seed {protocol.seed}. "
        "Probe: R^2 of a ridge regression from the latent to the state observation (positions: cos/sin of the "
        "angles and the cart position; velocities) and to the positions' rates of change over the last seed step, "
        "fitted on the training windows; velocities_from_rates: the velocities that the probed positions and rates "
        "imply (an angle's: cos q d(sin q)/dt - sin q d(cos q)/dt). rho: Spearman between H and the true energy.\n\n"
        + markdown_table(shown[columns])
        + "\n\n"
        + machine_line(machine)
        + "\n"
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", default="pendulum,cartpole", help="comma-separated systems or 'all'")
    parser.add_argument(
        "--models",
        default="pixel_achgn,pixel_hgn,pixel_dnn",
        help="comma-separated pixel models; name:encoder gives one model its own encoder (pixel_dnn:stacked)",
    )
    parser.add_argument("--output", type=Path, default=None, help="folder (default: runs/pixels-<time>)")
    parser.add_argument("--jobs", type=int, default=1, help="systems trained in parallel processes")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument(
        "--seeds",
        default=None,
        help="comma-separated seeds (instead of --seed): one run per seed in <output>/seed<N>, then their summary "
        "(python -m sb3_achgn.benchmarks.pixel_seeds) in <output>",
    )
    for name, value in asdict(PixelProtocol()).items():
        choices = ENCODERS if name == "encoder" else None
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(value), default=value, choices=choices)
    return parser


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = _parser().parse_args(argv)
    models = [name.strip() for name in args.models.split(",") if name.strip()]
    protocol = PixelProtocol(**{name: getattr(args, name) for name in asdict(PixelProtocol())})
    chosen = [model_and_encoder(entry, protocol) for entry in models]
    unknown = [name for name, _ in chosen if name not in PIXEL_WORLD_MODELS]
    if unknown:
        raise SystemExit(f"{PROG}: unknown pixel models {unknown}; valid: {', '.join(PIXEL_WORLD_MODELS)}")
    wrong = [entry for entry, (_, encoder) in zip(models, chosen, strict=True) if encoder not in ENCODERS]
    if wrong:
        raise SystemExit(f"{PROG}: unknown encoders in {wrong}; write name:encoder with one of {', '.join(ENCODERS)}")
    systems = parse_systems(args.systems)
    output = args.output or default_output("pixels")
    progress = show_progress() and not args.no_progress
    command = command_line("sb3_achgn.benchmarks.pixels", argv)
    if args.seeds is None:
        return run(systems, models, protocol, output, args.jobs, progress, command)
    try:
        seeds = [int(seed) for seed in args.seeds.split(",") if seed.strip()]
    except ValueError:
        raise SystemExit(f"{PROG}: --seeds takes comma-separated integers, got {args.seeds!r}") from None
    if not seeds or len(set(seeds)) < len(seeds):
        raise SystemExit(f"{PROG}: --seeds needs distinct seeds, got {args.seeds!r}")
    folders = [output / f"seed{seed}" for seed in seeds]
    for seed, folder in zip(seeds, folders, strict=True):
        run(systems, models, replace(protocol, seed=seed), folder, args.jobs, progress, command)
    return combine(folders, output, command=command)


def run(
    systems: list[str],
    models: list[str],
    protocol: PixelProtocol,
    output: Path,
    jobs: int,
    progress: bool,
    command: str,
) -> dict[str, Any]:
    """One run of the benchmark (every system and model, one seed) with its outputs written into ``output``."""
    output.mkdir(parents=True, exist_ok=True)
    if jobs > 1:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(jobs, mp_context=context) as pool:
            futures = [pool.submit(run_system, s, models, protocol, output, False) for s in systems]
            results = [future.result() for future in tqdm(futures, desc="systems", disable=not progress)]
    else:
        results = [run_system(s, models, protocol, output, progress) for s in systems]
    table = pd.DataFrame([row for result in results for row in result["rows"]])
    per_step = pd.DataFrame(
        [
            dict(system=system, model=name, step=step + 1, pixel_mse=float(value))
            for system, result in zip(systems, results, strict=True)
            for name, errors in result["per_step"].items()
            for step, value in enumerate(errors)
        ]
    )
    table.to_csv(output / "results.csv", index=False)
    per_step.to_csv(output / PER_STEP, index=False)
    for system, result in zip(systems, results, strict=True):
        frames_figure(system, result, protocol, output / f"frames_{system}.png")
    per_step_figure(per_step, output / "pixel_mse_per_step.png")
    machine = machine_info()
    report = {"command": command, "protocol": asdict(protocol), "machine": machine, "rows": table.to_dict("records")}
    publish(output, RUN_REPORT, report, markdown(table, protocol, command, machine))
    return report


if __name__ == "__main__":
    main()
