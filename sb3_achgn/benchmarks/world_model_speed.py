"""World-model training throughput: the hand-written Hamiltonian gradient against the autograd reference."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import torch as th

from sb3_achgn.world_models import make_world_model

TrainStep = Callable[[], th.Tensor]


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
        "| Hamiltonian gradient | transitions/s | ratio vs autograd | max rel. gradient difference |",
        "|---|---:|---:|---:|",
    ]
    differences = result["max_relative_gradient_difference"]
    for label, rate in result["transitions_per_s"].items():
        difference = f"{differences[label]:.1e}" if label in differences else "reference"
        lines.append(f"| {label} | {rate:,.0f} | {result['ratio_vs_autograd'][label]:.2f}x | {difference} |")
    return "\n".join(lines) + "\n"
