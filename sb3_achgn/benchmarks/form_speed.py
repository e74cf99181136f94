"""The ``forms`` section of ``python -m sb3_achgn.benchmarks.speed``: the cost of a gradient step of the Hamiltonian
models' forms against the paper-form AC-HGN, alternating rounds in one process.

Each variant is a registry name, optionally with keywords: ``achgn_mech[integrator='euler']``. One gradient step
is the trainer's (the loss over a batch of windows, backward, clipping, the optimizer's step), on random windows of
the system's sizes; the figure is the median over rounds of the mean seconds per step, and its ratio to the
reference (the first variant).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import pandas as pd
import torch as th

from sb3_achgn.utils.cli import parse_keyword_call
from sb3_achgn.utils.tables import markdown_table
from sb3_achgn.world_models import WorldModelTrainer, make_world_model

FORM_VARIANTS = (
    "achgn",
    "achgn_mech",
    "achgn_mech[action_embedding='zero_force',hamiltonian_sizes=(128,128)]",
    "achgn_coords",
    "lnn",
    "dnn_residual",
)
"""The default variants: the reference, the mechanical AC-HGN as registered and as it was before its configuration
force and narrower H, AC-HGN in coordinates, and the LNN and residual MLP beside them."""


def parse_variant(spec: str) -> tuple[str, dict[str, Any]]:
    """``"achgn_mech[integrator='euler']"`` -> ``("achgn_mech", {"integrator": "euler"})``."""
    name, kwargs = parse_keyword_call(spec, "model")
    return name, kwargs or {}


def bench_forms(
    system: str = "acrobot",
    variants: tuple[str, ...] = FORM_VARIANTS,
    batch: int = 64,
    unroll: int = 16,
    iterations: int = 10,
    repeats: int = 3,
    seed: int = 0,
) -> dict[str, Any]:
    """Median ms per gradient step of each variant over ``repeats`` alternating rounds of ``iterations`` steps."""
    trainers, data = {}, {}
    for spec in variants:
        name, kwargs = parse_variant(spec)
        th.manual_seed(seed)
        model = make_world_model(name, system=system, **kwargs)
        generator = th.Generator().manual_seed(seed)
        observations = th.randn(batch, unroll + 1, model.obs_dim, generator=generator)
        actions = th.rand(batch, unroll, model.act_dim, generator=generator) * 2 - 1
        model.set_normalization(observations.reshape(-1, model.obs_dim), actions.reshape(-1, model.act_dim))
        trainers[spec] = WorldModelTrainer(model, batch_size=batch, progress_bar=False)
        data[spec] = (observations, actions)
        trainers[spec].train_step(*data[spec])  # warm-up
    times: dict[str, list[float]] = {spec: [] for spec in variants}
    for _ in range(repeats):
        for spec, trainer in trainers.items():
            start = time.perf_counter()
            for _ in range(iterations):
                if trainer.train_step(*data[spec]) is None:
                    raise RuntimeError(f"a timed step of {spec} was not finite")
            times[spec].append(1000 * (time.perf_counter() - start) / iterations)
    medians = {spec: statistics.median(values) for spec, values in times.items()}
    reference = variants[0]
    return {
        "settings": {
            "system": system, "batch": batch, "unroll": unroll, "iterations": iterations, "repeats": repeats,
            "torch_threads": th.get_num_threads(), "reference": reference,
        },
        "ms_per_step": medians,
        "runs": times,
        "ratio": {spec: medians[spec] / medians[reference] for spec in variants},
    }  # fmt: skip


def forms_markdown(result: dict[str, Any]) -> str:
    settings = result["settings"]
    lines = [
        "### Gradient step of the Hamiltonian forms",
        "",
        f"{settings['system']}, batch {settings['batch']}, {settings['unroll']}-step windows, the trainer's step "
        f"(loss, backward, clipping, optimizer); medians of {settings['repeats']} alternating rounds of "
        f"{settings['iterations']} steps, {settings['torch_threads']} torch threads.",
        "",
    ]
    cells = [[f"`{spec}`", f"{ms:.1f}", f"{result['ratio'][spec]:.2f}x"] for spec, ms in result["ms_per_step"].items()]
    columns = ["model", "ms per gradient step", f"ratio to {settings['reference']}"]
    return "\n".join([*lines, markdown_table(pd.DataFrame(cells, columns=columns), align=("left", "right", "right"))])
