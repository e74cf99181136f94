"""World-model training speed: the hand-written Hamiltonian gradient against the autograd reference, and an ensemble
of E members (one vectorised model) against one member per gradient step; with what the ensemble buys: the held-out
MAE of its elites against one model trained alike."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import pandas as pd
import torch as th

from sb3_achgn.data import generate_trajectories
from sb3_achgn.utils.tables import markdown_table
from sb3_achgn.world_models import WorldModelEnsemble, WorldModelTrainer, make_world_model, predict
from sb3_achgn.world_models.evaluation import mean_ci95, score, step_errors

TrainStep = Callable[[], th.Tensor]
WHOLE = "whole_range"  # the accuracy comparison's initial states (sb3_achgn.data.sample_initial_states)
CI95 = (
    "±: the half-width of a normal 95 % confidence interval over the test windows (1.96 standard errors of the "
    "per-window MAE; for the difference, of the paired per-window differences)."
)
"""What the ± of the accuracy table is (:func:`sb3_achgn.world_models.evaluation.mean_ci95`), printed under it."""


def _setup(mode: str, system: str, width: int, batch: int, steps: int, seed: int) -> tuple[Any, th.Tensor, th.Tensor]:
    th.manual_seed(seed)
    model = make_world_model(
        "achgn", system=system, hidden_sizes=(width, width), hamiltonian_sizes=(width, width), hamiltonian_gradient=mode
    )
    generator = th.Generator().manual_seed(seed)
    observations = th.randn(batch, steps + 1, model.obs_dim, generator=generator)
    actions = th.rand(batch, steps, model.act_dim, generator=generator) * 2 - 1
    return model, observations, actions


def _train_step(model: Any, observations: th.Tensor, actions: th.Tensor, compiled: bool) -> TrainStep:
    optimizer = th.optim.Adam(model.parameters(), lr=1e-4)
    loss_fn = th.compile(model.loss) if compiled else model.loss

    def step() -> th.Tensor:
        loss, _ = loss_fn(observations, actions)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss.detach()

    return step


def _agreement(system: str, width: int, batch: int, steps: int, seed: int, compiled: bool) -> float:
    """Largest relative difference of the parameter gradients of one loss, against the autograd reference."""
    gradients = []
    for mode, use_compile in (("autograd", False), ("analytic", compiled)):
        model, observations, actions = _setup(mode, system, width, batch, steps, seed)
        model.eval()  # no encoder noise, no GECO update: the same function twice
        loss_fn = th.compile(model.loss) if use_compile else model.loss
        loss, _ = loss_fn(observations, actions)
        gradients.append(th.autograd.grad(loss, list(model.parameters())))
    return max(
        float((a - b).norm() / b.norm().clamp_min(1e-12)) for a, b in zip(gradients[0], gradients[1], strict=True)
    )


def bench_world_model(
    system: str = "cart2pole",
    width: int = 256,
    batch: int = 256,
    steps: int = 16,
    iterations: int = 10,
    repeats: int = 3,
    compile_: bool = False,
    seed: int = 0,
) -> dict[str, Any]:
    """Median transitions/s of each variant over ``repeats`` rounds of ``iterations`` training steps."""
    variants = {"analytic": ("analytic", False), "autograd": ("autograd", False)}
    if compile_:
        variants["analytic_compiled"] = ("analytic", True)
    runners = {}
    for label, (mode, compiled) in variants.items():
        model, observations, actions = _setup(mode, system, width, batch, steps, seed)
        runners[label] = _train_step(model, observations, actions, compiled)
        runners[label]()  # warm-up (and compilation)
    rates: dict[str, list[float]] = {label: [] for label in variants}
    for _ in range(repeats):
        for label, run in runners.items():
            start = time.perf_counter()
            for _ in range(iterations):
                run()
            rates[label].append(iterations * batch * steps / (time.perf_counter() - start))
    medians = {label: statistics.median(values) for label, values in rates.items()}
    return {
        "settings": {
            "system": system,
            "width": width,
            "batch": batch,
            "unroll": steps,
            "iterations": iterations,
            "repeats": repeats,
            "torch_threads": th.get_num_threads(),
        },
        "transitions_per_s": medians,
        "runs": rates,
        "ratio_vs_autograd": {label: medians[label] / medians["autograd"] for label in medians},
        "max_relative_gradient_difference": {
            "analytic": _agreement(system, width, 8, 4, seed, False),
            **({"analytic_compiled": _agreement(system, width, 8, 4, seed, True)} if compile_ else {}),
        },
    }


def world_model_markdown(result: dict[str, Any]) -> str:
    settings = result["settings"]
    lines = [
        "### World-model training throughput (AC-HGN)",
        "",
        f"{settings['system']}, width {settings['width']}, batch {settings['batch']}, {settings['unroll']}-step "
        f"unroll, forward + backward + Adam step; medians of {settings['repeats']} alternating rounds of "
        f"{settings['iterations']} steps, {settings['torch_threads']} torch threads.",
        "",
    ]
    differences = result["max_relative_gradient_difference"]
    cells = []
    for label, rate in result["transitions_per_s"].items():
        difference = f"{differences[label]:.1e}" if label in differences else "reference"
        cells.append([label, f"{rate:,.0f}", f"{result['ratio_vs_autograd'][label]:.2f}x", difference])
    columns = ["Hamiltonian gradient", "transitions/s", "ratio vs autograd", "max rel. gradient difference"]
    return "\n".join([*lines, markdown_table(pd.DataFrame(cells, columns=columns), align=("left", *["right"] * 3))])


def _timed_steps(trainer: WorldModelTrainer, observations: th.Tensor, actions: th.Tensor, iterations: int) -> float:
    """Seconds per ``train_step`` (loss, backward, clipping, AdamW step, the periodic snapshot)."""
    synchronize = th.cuda.synchronize if observations.is_cuda else (lambda: None)
    synchronize()
    start = time.perf_counter()
    for _ in range(iterations):
        if trainer.train_step(observations, actions) is None:
            raise RuntimeError("a timed step was not finite")
    synchronize()
    return (time.perf_counter() - start) / iterations


def bench_ensemble(
    members: tuple[str, ...] = ("achgn", "dnn_residual"),
    system: str = "pendulum",
    ensemble_size: int = 7,
    batch: int = 64,
    steps: int = 16,
    iterations: int = 10,
    repeats: int = 5,
    device: str = "cpu",
    seed: int = 0,
) -> dict[str, Any]:
    """Median seconds per gradient step, in alternating rounds, of: an ensemble (each member its own batch of
    ``batch`` windows), one member (one batch), ``ensemble_size`` separate members stepped one after another, and
    one member on ``ensemble_size * batch`` windows (the same arithmetic as the ensemble in dense matrices: the
    floor that a vectorised ensemble approaches where one member already keeps the hardware busy)."""
    rows = []
    for name in members:
        th.manual_seed(seed)
        ensemble = WorldModelEnsemble(name, ensemble_size, min(5, ensemble_size), system=system, seed=seed)
        singles = [make_world_model(name, system=system) for _ in range(ensemble_size + 1)]
        generator = th.Generator().manual_seed(seed)
        # (E, B, T + 1, obs_dim) and (E, B, T, act_dim): member e's batch is row e
        observations = th.randn(ensemble_size, batch, steps + 1, ensemble.obs_dim, generator=generator).to(device)
        actions = (th.rand(ensemble_size, batch, steps, ensemble.act_dim, generator=generator) * 2 - 1).to(device)
        trainers = [WorldModelTrainer(model, progress_bar=False, device=device) for model in singles]
        ensemble_trainer = WorldModelTrainer(ensemble, progress_bar=False, device=device)
        # label -> (trainer, observations, actions) of one timed variant
        variants = {
            "one_member": [(trainers[0], observations[0], actions[0])],
            "ensemble": [(ensemble_trainer, observations, actions)],
            "separate_members": [(trainers[i], observations[i], actions[i]) for i in range(ensemble_size)],
            "one_member_all_windows": [(trainers[-1], observations.flatten(0, 1), actions.flatten(0, 1))],
        }
        for runs in variants.values():  # warm-up
            for trainer, obs, act in runs:
                _timed_steps(trainer, obs, act, 1)
        times: dict[str, list[float]] = {label: [] for label in variants}
        for _ in range(repeats):
            for label, runs in variants.items():
                times[label].append(sum(_timed_steps(trainer, obs, act, iterations) for trainer, obs, act in runs))
        medians = {label: statistics.median(values) for label, values in times.items()}
        rows.append(
            {
                "member": name,
                "seconds_per_step": medians,
                "ratio_vs_one_member": {label: value / medians["one_member"] for label, value in medians.items()},
                "runs": times,
            }
        )
    return {
        "settings": {
            "system": system,
            "ensemble_size": ensemble_size,
            "batch_per_member": batch,
            "unroll": steps,
            "iterations": iterations,
            "repeats": repeats,
            "device": device,
            "torch_threads": th.get_num_threads(),
            "goal_ratio": 3.0,
        },
        "rows": rows,
    }


def ensemble_markdown(result: dict[str, Any]) -> str:
    settings = result["settings"]
    size, batch = settings["ensemble_size"], settings["batch_per_member"]
    lines = [
        f"### World-model ensemble: {size} members as one vectorised model against one member",
        "",
        f"{settings['system']}, the members' default sizes, {batch} windows of {settings['unroll']} steps per member, "
        f"one `WorldModelTrainer.train_step` (forward, backward, clipping, AdamW) on {settings['device']}; medians "
        f"of {settings['repeats']} alternating rounds of {settings['iterations']} steps, {settings['torch_threads']} "
        f"torch threads. Goal: the ensemble within {settings['goal_ratio']:.0f}x of one member's time per step. "
        f"The last column is one member on all {size * batch} windows, the ensemble's arithmetic in dense matrices.",
        "",
    ]
    cells = []
    for row in result["rows"]:
        ms = {label: 1e3 * value for label, value in row["seconds_per_step"].items()}
        ratio = row["ratio_vs_one_member"]
        met = "yes" if ratio["ensemble"] <= settings["goal_ratio"] else "no"
        cells.append([row["member"], f"{ms['one_member']:.1f}", f"{ms['ensemble']:.1f}", f"{ratio['ensemble']:.2f}x"])
        cells[-1] += [met, f"{ms['separate_members']:.1f}", f"{ratio['separate_members']:.2f}x"]
        cells[-1] += [f"{ms['one_member_all_windows']:.1f}", f"{ratio['one_member_all_windows']:.2f}x"]
    columns = ["member", "one member (ms/step)", f"ensemble of {size}", "ratio", "goal met"]
    columns += [f"{size} separate members", "ratio", f"one member, {size * batch} windows", "ratio"]
    align = ("left", "right", "right", "right", "left", "right", "right", "right", "right")
    return "\n".join([*lines, markdown_table(pd.DataFrame(cells, columns=columns), align=align)])


def bench_ensemble_accuracy(
    members: tuple[str, ...] = ("achgn", "dnn_residual"),
    system: str = "pendulum",
    ensemble_size: int = 7,
    n_elites: int = 5,
    gradient_steps: int = 1500,
    batch: int = 64,
    n_trajectories: int = 100,
    n_val_trajectories: int = 25,
    n_test_trajectories: int = 50,
    length: int = 200,
    steps: int = 16,
    stride: int = 4,
    device: str = "cpu",
    seed: int = 0,
    **member_kwargs: Any,
) -> dict[str, Any]:
    """Held-out open-loop MAE (32-step test windows) of one model and of an ensemble of ``ensemble_size`` of it
    predicting with its ``n_elites`` elites' mean, each fitted by ``WorldModelTrainer.fit`` on the same windows
    (``steps``-step windows every ``stride`` steps of ``n_trajectories`` whole-range trajectories) with the same
    ``gradient_steps``, ``batch`` windows per member and seed; both keep their best state by validation MAE
    (trajectories from seed + 1), and the ensemble chooses its elites there. Test trajectories come from seed + 2.
    """
    train = generate_trajectories(system, n_trajectories, length, seed, initial_states=WHOLE).windows(steps, stride)
    val = generate_trajectories(system, n_val_trajectories, length, seed + 1, initial_states=WHOLE).test_windows()
    test = generate_trajectories(system, n_test_trajectories, length, seed + 2, initial_states=WHOLE).test_windows()
    settings = {"gradient_steps": gradient_steps, "batch_size": batch, "seed": seed, "device": device}
    rows = []
    for name in members:
        th.manual_seed(seed)
        single = make_world_model(name, system=system, **member_kwargs)
        ensemble = WorldModelEnsemble(name, ensemble_size, n_elites, system=system, seed=seed, **member_kwargs)
        fits = {
            label: WorldModelTrainer(model, progress_bar=False, **settings).fit(train, val)
            for label, model in (("single", single), ("ensemble", ensemble))
        }
        predictions = {"single": predict(single, test), "ensemble": predict(ensemble, test)}
        results = {label: score(values, test) for label, values in predictions.items()}
        # paired over the same test windows: the ensemble's per-window MAE minus the single model's, (W,)
        errors = {label: step_errors(values, test).mean(axis=(1, 2)) for label, values in predictions.items()}
        difference, difference_ci95 = mean_ci95(errors["ensemble"] - errors["single"])
        member_mae = ensemble.member_errors(test)
        rows.append(
            {
                "member": name,
                "test_mae": {label: result.mae for label, result in results.items()},
                "test_ci95": {label: result.ci95 for label, result in results.items()},
                "difference": difference,
                "difference_ci95": difference_ci95,
                "member_test_mae": member_mae.tolist(),
                "elites": ensemble.elite_indices.tolist(),
                "best_step": {label: fit.best_step for label, fit in fits.items()},
                "best_val_mae": {label: fit.best_val_mae for label, fit in fits.items()},
                "nonfinite_steps": {label: fit.nonfinite_steps for label, fit in fits.items()},
                "wall_clock_s": {label: fit.wall_clock_s for label, fit in fits.items()},
            }
        )
    return {
        "settings": {
            "system": system,
            "initial_states": "whole_range",
            "ensemble_size": ensemble_size,
            "n_elites": n_elites,
            "gradient_steps": gradient_steps,
            "batch_per_member": batch,
            "trajectories": {"train": n_trajectories, "val": n_val_trajectories, "test": n_test_trajectories},
            "length": length,
            "train_windows": {"count": len(train), "steps": steps, "stride": stride},
            "val_windows": len(val),
            "test_windows": len(test),
            "seed": seed,
            "device": device,
            "torch_threads": th.get_num_threads(),
            "member_kwargs": member_kwargs,
        },
        "rows": rows,
    }


def ensemble_accuracy_markdown(result: dict[str, Any]) -> str:
    settings = result["settings"]
    size, elites, windows = settings["ensemble_size"], settings["n_elites"], settings["train_windows"]
    trajectories = settings["trajectories"]
    lines = [
        f"### World-model ensemble: held-out accuracy of {elites} elites of {size} against one model",
        "",
        f"Goal: the elites' held-out MAE no worse than a single model's. {settings['system']}, whole-range initial "
        f"states; {trajectories['train']} training trajectories of {settings['length']} steps "
        f"({windows['count']} windows of {windows['steps']} steps, stride {windows['stride']}), validation on "
        f"{settings['val_windows']} windows of {trajectories['val']} other trajectories, test on "
        f"{settings['test_windows']} windows of {trajectories['test']} more. Each fitted by `WorldModelTrainer.fit` "
        f"with {settings['gradient_steps']} gradient steps of {settings['batch_per_member']} windows (per member: each "
        f"on its own bootstrap), seed {settings['seed']}, the best state by validation MAE kept; the ensemble predicts "
        f"with the mean of the {elites} members with the lowest validation MAE. Test MAE: open loop over 32-step "
        "windows, raw units, with 95% CIs over windows; the difference is paired over the same windows.",
        "",
    ]
    cells = []
    for row in result["rows"]:
        mae, ci, seconds, members = row["test_mae"], row["test_ci95"], row["wall_clock_s"], row["member_test_mae"]
        intervals = [f"{mae[label]:.4f} ± {ci[label]:.4f}" for label in ("single", "ensemble")]
        difference = f"{row['difference']:+.4f} ± {row['difference_ci95']:.4f}"
        met = "yes" if mae["ensemble"] <= mae["single"] else "no"
        spread, fit = f"{min(members):.4f}..{max(members):.4f}", f"{seconds['single']:.1f} / {seconds['ensemble']:.1f}"
        cells.append([row["member"], *intervals, difference, met, spread, fit])
    columns = [
        "member", "single model", "elites' mean", "difference (ensemble - single)", "goal met",
        f"{size} members, each (min..max)", "fit time single / ensemble (s)",
    ]  # fmt: skip
    align = ("left", "right", "right", "right", "left", "right", "right")
    lines += [markdown_table(pd.DataFrame(cells, columns=columns), align=align), CI95]
    verdicts = []
    for row in result["rows"]:
        mae, difference, ci = row["test_mae"], row["difference"], row["difference_ci95"]
        change = f"{abs(difference) / mae['single']:.0%} {'lower' if difference <= 0 else 'higher'}"
        certain = "the paired CI excludes 0" if abs(difference) > ci else "within the paired CI of 0"
        held = "held" if mae["ensemble"] <= mae["single"] else "not held"
        verdicts.append(f"{row['member']}: {held} ({change}, {certain})")
    return "\n".join([*lines, "", f"Did the goal hold? {'; '.join(verdicts)}."]) + "\n"
