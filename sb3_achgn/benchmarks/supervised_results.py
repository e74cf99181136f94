"""Results of the supervised benchmark: the paper's numbers, the CSV files, the overall row and table.md."""

from __future__ import annotations

import csv
import math
import statistics
from pathlib import Path
from typing import Any

import numpy as np

from sb3_achgn.envs import SYSTEMS
from sb3_achgn.world_models import PAPER_MODELS, REGULARIZED_MODELS

# Published test MAE, docs/achgn.md (paper Table 2): system -> model -> MAE.
PAPER_TABLE2: dict[str, dict[str, float]] = {
    system: dict(zip(PAPER_MODELS, values, strict=True))
    for system, values in {
        "reacher": (0.464, 0.202, 0.152, 0.042, 0.081, 0.070),
        "pendulum": (0.039, 0.031, 0.028, 0.011, 0.010, 0.010),
        "cartpole": (0.810, 0.222, 0.165, 0.099, 0.100, 0.084),
        "cart2pole": (0.643, 0.253, 0.249, 0.129, 0.104, 0.084),
        "acrobot": (0.908, 0.889, 0.869, 0.455, 0.391, 0.754),
        "cart3pole": (1.011, 0.790, 0.786, 0.574, 0.370, 0.304),
        "acro3bot": (1.190, 1.117, 1.119, 1.175, 0.622, 0.485),
    }.items()
}
# The overall row of Table 2 (mean over the seven systems) and Table 3's overall numbers of the regularized variants.
PAPER_OVERALL: dict[str, float] = {
    **dict(zip(PAPER_MODELS, (0.724, 0.501, 0.481, 0.355, 0.240, 0.256), strict=True)),
    **dict(zip(REGULARIZED_MODELS, (0.303, 0.343, 0.313, 0.346), strict=True)),
}
LABELS = {
    "dnn": "DNN",
    "dnn_residual": "DNN (residual)",
    "hgn": "HGN",
    "inp_hgn": "INP-HGN",
    "lnn": "LNN",
    "achgn": "AC-HGN",
    "achgn_star": "AC-HGN*",
    "achgn_paper": "AC-HGN (paper form)",
    "achgn_star_paper": "AC-HGN* (paper form)",
}
LABELS.update({name: "AC-HGN-" + name.split("_")[1].upper() for name in REGULARIZED_MODELS})

RESULT_FIELDS = (
    "system", "model", "mae", "ci95", "n_windows", "train_seconds", "steps", "best_step", "nonfinite_steps",
    "paper_mae", "best_val_mae", "status",
)  # fmt: skip
_INTS, _STRINGS = {"n_windows", "steps", "best_step", "nonfinite_steps"}, {"system", "model", "status"}


PAPER_FORMS = {"achgn_paper": "achgn", "achgn_star_paper": "achgn_star"}
"""Our names of the paper's own AC-HGN and AC-HGN* (eq. 3's action embedding, absolute decoding) -> its names."""


def paper_mae(system: str, model: str) -> float | None:
    """The published test MAE of ``model`` (or of the paper's model it is the faithful form of) on ``system``."""
    return PAPER_TABLE2.get(system, {}).get(PAPER_FORMS.get(model, model))


def paper_overall(model: str, systems: list[str]) -> float | None:
    """The published overall MAE where our systems are the seven, else the mean of Table 2 over our systems."""
    if set(systems) == set(SYSTEMS):
        return PAPER_OVERALL.get(PAPER_FORMS.get(model, model))
    values = [paper_mae(system, model) for system in systems]
    return None if None in values else statistics.fmean(values)


def _parse(key: str, text: str) -> Any:
    if key in _STRINGS:
        return text
    if text == "":
        return None
    return int(text) if key in _INTS else float(text)


def read_results(output: Path) -> tuple[dict[tuple[str, str], dict[str, Any]], dict[tuple[str, str], np.ndarray]]:
    """The finished runs of ``results.csv`` and their per-step errors from ``per_step.csv``, by (system, model)."""
    rows, per_step = {}, {}
    if (output / "results.csv").exists():
        with (output / "results.csv").open(newline="") as file:
            for raw in csv.DictReader(file):
                row = {key: _parse(key, raw[key]) for key in RESULT_FIELDS}
                row["paper_mae"] = paper_mae(row["system"], row["model"])  # a lookup, current with the table
                rows[row["system"], row["model"]] = row
    if (output / "per_step.csv").exists():
        steps: dict[tuple[str, str], dict[int, float]] = {}
        with (output / "per_step.csv").open(newline="") as file:
            for raw in csv.DictReader(file):
                steps.setdefault((raw["system"], raw["model"]), {})[int(raw["step"])] = float(raw["mae"])
        per_step = {key: np.array([values[s] for s in sorted(values)]) for key, values in steps.items()}
    return {key: row for key, row in rows.items() if key in per_step}, per_step


def append_result(output: Path, row: dict[str, Any], per_step: np.ndarray) -> None:
    """Append one finished run to ``results.csv`` and ``per_step.csv`` (headers on first write)."""
    steps = [
        {"system": row["system"], "model": row["model"], "step": step, "mae": float(mae)}
        for step, mae in enumerate(per_step, start=1)
    ]
    # per_step.csv first: a row in results.csv is what marks a run finished for --resume.
    for name, columns, lines in (("per_step.csv", tuple(steps[0]), steps), ("results.csv", RESULT_FIELDS, [row])):
        path = output / name
        new = not path.exists()
        with path.open("a", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=columns)
            if new:
                writer.writeheader()
            writer.writerows({key: "" if value is None else value for key, value in line.items()} for line in lines)


def overall(rows: list[dict[str, Any]], systems: list[str], models: list[str]) -> dict[str, dict[str, Any]]:
    """Per model: the mean MAE over systems (as the paper's overall row) and its CI (independent systems)."""
    summary = {}
    for model in models:
        chosen = [row for row in rows if row["model"] == model]
        summary[model] = {
            "mae": statistics.fmean(row["mae"] for row in chosen),
            "ci95": math.sqrt(sum(row["ci95"] ** 2 for row in chosen)) / len(chosen),
            "paper_mae": paper_overall(model, systems),
        }
    return summary


def fmt(value: float | None, digits: int = 4) -> str:
    return "—" if value is None else f"{value:.{digits}g}"


def markdown_report(
    rows: list[dict[str, Any]], summary: dict[str, dict[str, Any]], systems: list[str], models: list[str], head: str
) -> str:
    """table.md: the MAE table beside the paper's numbers, then the wall-clock of training."""
    by_key = {(row["system"], row["model"]): row for row in rows}

    def cell(entry: dict[str, Any]) -> str:
        return f"{fmt(entry['mae'])} ± {fmt(entry['ci95'], 2)} ({fmt(entry['paper_mae'])})"

    lines = [head, "", "| system | " + " | ".join(models) + " |", "|---|" + "---:|" * len(models)]
    lines += [f"| {s} | " + " | ".join(cell(by_key[s, m]) for m in models) + " |" for s in systems]
    lines.append("| overall | " + " | ".join(cell(summary[m]) for m in models) + " |")
    lines += [
        "",
        "Cells: our test MAE ± 95% CI over windows (the paper's, Table 2; Table 3 for the regularized overall; "
        "—: none published). Overall: the mean over the systems above, its CI from theirs as independent; the "
        "paper's overall is its published one for all seven systems, else the mean of Table 2 over these systems.",
        "",
        "### Wall-clock of training (validation included)",
        "",
        "| model | total (s) | median per system (s) | ms per gradient step | early stops | diverged |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for model in models:
        chosen = [row for row in rows if row["model"] == model]
        seconds = [row["train_seconds"] for row in chosen]
        steps = sum(row["steps"] or 0 for row in chosen)
        per_step = f"{1000 * sum(seconds) / steps:.1f}" if steps else "—"
        stops = sum(row["status"] == "stopped_early" for row in chosen)
        diverged = sum(row["status"] == "diverged" for row in chosen)
        lines.append(
            f"| {model} | {sum(seconds):.1f} | {statistics.median(seconds):.1f} | {per_step} | {stops} | {diverged} |"
        )
    return "\n".join(lines) + "\n"
