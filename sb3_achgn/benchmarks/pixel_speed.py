"""Section ``pixels`` of the speed benchmark: wall-clock of one gradient step of the pixel world models.

Each pixel model (at each frame size; ``name:encoder`` entries pick the encoder, ``stacked`` by default) against
the state-vector AC-HGN on the same system, batch and window length, alternating rounds in one process, medians
over repeats. A step is what :class:`WorldModelTrainer.train_step` does:
loss over the unrolled window, backward, clipping and an AdamW step. Frames are random here: the cost does not depend
on what they show, once denormal floats are flushed (``torch.set_flush_denormal``), which the section does as the
pixel benchmark does; without it, a decoder trained on dark frames ran 4.7x slower per step on this CPU.
"""

from __future__ import annotations

import statistics
from typing import Any

import pandas as pd
import torch as th
from tqdm.auto import tqdm

from sb3_achgn.benchmarks.world_model_speed import _timed_steps
from sb3_achgn.utils.progress import show_progress
from sb3_achgn.utils.tables import markdown_table
from sb3_achgn.world_models import WorldModelTrainer, make_world_model
from sb3_achgn.world_models.pixels import make_pixel_world_model

REFERENCE = "achgn"
"""The state-vector model the pixel models are timed against."""


def bench_pixels(
    system: str,
    models: list[str],
    frame_sizes: list[int],
    batch: int,
    steps: int,
    iterations: int,
    repeats: int,
    seed: int = 0,
) -> dict[str, Any]:
    """Median seconds per gradient step of each (pixel model, frame size) and of the state AC-HGN, and the ratios."""
    th.set_flush_denormal(True)
    generator = th.Generator().manual_seed(seed)
    candidates: dict[str, tuple[WorldModelTrainer, th.Tensor, th.Tensor]] = {}
    th.manual_seed(seed)
    reference = make_world_model(REFERENCE, system=system)
    actions = th.rand(batch, steps, reference.act_dim, generator=generator) * 2 - 1
    states = th.randn(batch, steps + 1, reference.obs_dim, generator=generator)
    candidates[REFERENCE] = (WorldModelTrainer(reference, progress_bar=False), states, actions)
    labels: dict[str, tuple[str, str | None, int | None]] = {REFERENCE: (REFERENCE, None, None)}  # model, encoder, S
    for size in frame_sizes:
        for entry in models:
            name, _, encoder = entry.partition(":")
            encoder = encoder or "stacked"
            model = make_pixel_world_model(name, system=system, frame_size=size, encoder=encoder)
            frames = th.rand(batch, steps + 1, model.obs_dim, generator=generator)
            candidates[f"{entry}@{size}"] = (WorldModelTrainer(model, progress_bar=False), frames, actions)
            labels[f"{entry}@{size}"] = (name, encoder, size)
    for trainer, observations, acts in candidates.values():
        trainer.train_step(observations, acts)  # warm-up
    times: dict[str, list[float]] = {key: [] for key in candidates}
    for _ in tqdm(range(repeats), desc="pixel models", disable=not show_progress()):
        for key, (trainer, observations, acts) in candidates.items():
            times[key].append(_timed_steps(trainer, observations, acts, iterations))
    medians = {key: statistics.median(runs) for key, runs in times.items()}
    rows = [
        {
            "model": labels[key][0],
            "encoder": labels[key][1],
            "frame_size": labels[key][2],
            "ms_per_step": 1e3 * seconds,
            "ratio": seconds / medians[REFERENCE],
            "runs_ms": [1e3 * run for run in times[key]],
        }
        for key, seconds in medians.items()
    ]
    settings = dict(system=system, batch=batch, steps=steps, iterations=iterations, repeats=repeats)
    return {"settings": settings, "rows": rows}


def pixel_markdown(result: dict[str, Any]) -> str:
    settings = result["settings"]
    frame = pd.DataFrame(
        [
            {
                "model": row["model"],
                "encoder": row.get("encoder") or "",
                "frames": f"{row['frame_size']} x {row['frame_size']}" if row["frame_size"] else "state vector",
                "ms per gradient step": f"{row['ms_per_step']:.1f}",
                f"ratio to {REFERENCE}": f"{row['ratio']:.1f}x",
            }
            for row in result["rows"]
        ]
    )
    return "\n".join(
        [
            "### Pixel world models: one gradient step",
            "",
            f"{settings['system']}, batch {settings['batch']}, windows of {settings['steps']} steps (3 seed frames), "
            f"{settings['iterations']} steps per round, medians of {settings['repeats']} alternating rounds.",
            "",
            markdown_table(frame, align=("left", "left", "left", "right", "right")),
            "",
        ]
    )
