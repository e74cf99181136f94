"""Results of the supervised benchmark: the paper's numbers, the CSV files, the overall row and table.md."""

from __future__ import annotations

import math
import statistics
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_achgn.envs import SYSTEMS
from sb3_achgn.utils.tables import markdown_table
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

STATUSES = {
    "ok": "trained for every gradient step",
    "stopped_early": "stopped early (validation MAE stopped improving)",
    "nonfinite": "some steps had a non-finite loss or gradient (skipped; the last good state was restored)",
    "diverged": "training gave up after non-finite steps in a row; the last good state was tested",
}
"""A run's ``status`` in ``results.csv``: the worst thing that happened to its training, worst last (a run with
non-finite steps that also stopped early is ``nonfinite``)."""

MAE_CI = (
    "±: the half-width of a normal 95 % confidence interval over the test windows (1.96 standard errors of the "
    "per-window MAE). Overall: the mean over the systems above, ± the root-sum-square of their half-widths over "
    "their number (the interval of a mean of independent estimates)."
)
"""What the ± of the MAE table is, printed under it (one method per kind of figure)."""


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


def run_status(diverged: bool, nonfinite_steps: int, stopped: bool) -> str:
    """The run's :data:`STATUSES` entry: diverged, else nonfinite (any non-finite step), else stopped_early or ok."""
    if diverged:
        return "diverged"
    if nonfinite_steps:
        return "nonfinite"
    return "stopped_early" if stopped else "ok"


def _parse(key: str, text: str) -> Any:
    if key in _STRINGS:
        return text
    if text == "":
        return None
    return int(text) if key in _INTS else float(text)  # float() of the CSV's repr: exact


def read_results(output: Path) -> tuple[dict[tuple[str, str], dict[str, Any]], dict[tuple[str, str], np.ndarray]]:
    """The finished runs of ``results.csv`` and their per-step errors from ``per_step.csv``, by (system, model)."""
    rows, per_step = {}, {}
    if (output / "results.csv").exists():
        frame = pd.read_csv(output / "results.csv", dtype=str, keep_default_na=False)  # parsed by _parse, exactly
        for raw in frame.to_dict("records"):
            row = {key: _parse(key, raw[key]) for key in RESULT_FIELDS}
            row["paper_mae"] = paper_mae(row["system"], row["model"])  # a lookup, current with the table
            # Files written before the nonfinite status said ok / stopped_early whatever the non-finite steps.
            diverged, stopped = row["status"] == "diverged", row["status"] == "stopped_early"
            row["status"] = run_status(diverged, row["nonfinite_steps"] or 0, stopped)
            rows[row["system"], row["model"]] = row
    if (output / "per_step.csv").exists():
        # Python's float() of the written repr: exact (pandas' own parser may miss the last digit).
        frame = pd.read_csv(output / "per_step.csv", dtype={"system": str, "model": str}, converters={"mae": float})
        for key, group in frame.groupby(["system", "model"], sort=False):
            per_step[key] = group.sort_values("step")["mae"].to_numpy(dtype=float)
    return {key: row for key, row in rows.items() if key in per_step}, per_step


def append_result(output: Path, row: dict[str, Any], per_step: np.ndarray) -> None:
    """Append one finished run to ``results.csv`` and ``per_step.csv`` (headers on first write)."""
    steps = pd.DataFrame(
        {
            "system": row["system"],
            "model": row["model"],
            "step": np.arange(1, len(per_step) + 1),
            "mae": np.asarray(per_step, dtype=np.float64),
        }
    )
    # per_step.csv first: a row in results.csv is what marks a run finished for --resume.
    for name, frame in (("per_step.csv", steps), ("results.csv", pd.DataFrame([row], columns=RESULT_FIELDS))):
        path = output / name
        frame.to_csv(path, mode="a", header=not path.exists(), index=False)  # None: an empty cell


def overall(rows: list[dict[str, Any]], systems: list[str], models: list[str]) -> dict[str, dict[str, Any]]:
    """Per model: the mean MAE over systems (as the paper's overall row) and its CI (see :data:`MAE_CI`)."""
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


def _index_table(frame: pd.DataFrame) -> list[str]:
    """Markdown lines of a frame of cells, its index the first column (left-aligned, the others right)."""
    return markdown_table(frame, index=True, align=("left", *["right"] * len(frame.columns))).splitlines()


MARKS = {"nonfinite": " †", "diverged": " ‡"}
"""Marks of the MAE cells of runs whose training had non-finite steps."""


def mae_frame(
    rows: list[dict[str, Any]], summary: dict[str, dict[str, Any]], systems: list[str], models: list[str]
) -> pd.DataFrame:
    """Systems (and ``overall``) by models: ``MAE ± CI (paper's)``, marked where training had non-finite steps."""

    def cell(entry: dict[str, Any]) -> str:
        mark = MARKS.get(entry.get("status", ""), "")
        return f"{fmt(entry['mae'])} ± {fmt(entry['ci95'], 2)} ({fmt(entry['paper_mae'])}){mark}"

    by_key = {(row["system"], row["model"]): row for row in rows}
    cells = {m: [cell(by_key[s, m]) for s in systems] + [cell(summary[m])] for m in models}
    return pd.DataFrame(cells, index=pd.Index([*systems, "overall"], name="system"))


def wall_clock_frame(rows: list[dict[str, Any]], models: list[str]) -> pd.DataFrame:
    """Per model: training seconds (total, median per system), ms per gradient step and its runs by status."""
    records = []
    for model in models:
        chosen = pd.DataFrame([row for row in rows if row["model"] == model])
        seconds, steps = chosen["train_seconds"], pd.to_numeric(chosen["steps"]).sum()  # None (diverged): skipped
        status = chosen["status"].value_counts()
        records.append(
            {
                "model": model,
                "total (s)": f"{seconds.sum():.1f}",
                "median per system (s)": f"{seconds.median():.1f}",
                "ms per gradient step": f"{1000 * seconds.sum() / steps:.1f}" if steps else "—",
                "early stops": int(status.get("stopped_early", 0)),
                "runs with non-finite steps": int(status.get("nonfinite", 0)),
                "diverged": int(status.get("diverged", 0)),
            }
        )
    return pd.DataFrame(records).set_index("model")


def markdown_report(
    rows: list[dict[str, Any]], summary: dict[str, dict[str, Any]], systems: list[str], models: list[str], head: str
) -> str:
    """table.md: the MAE table beside the paper's numbers, then the wall-clock of training."""
    statuses = {row["status"] for row in rows}
    marks = [f"{mark.strip()}: {STATUSES[status]}." for status, mark in MARKS.items() if status in statuses]
    lines = [head, "", *_index_table(mae_frame(rows, summary, systems, models)), ""]
    lines += [
        " ".join(
            [
                "Cells: our test MAE ± 95% CI (the paper's, Table 2; Table 3 for the regularized overall; —: none "
                "published); the paper's overall is its published one for all seven systems, else the mean of "
                "Table 2 over these systems.",
                *marks,
            ]
        ),
        "",
        MAE_CI,
        "",
        "### Wall-clock of training (validation included)",
        "",
        *_index_table(wall_clock_frame(rows, models)),
        "",
        "Runs by status (results.csv's `status`): "
        + "; ".join(f"{key}: {text}" for key, text in STATUSES.items())
        + ".",
    ]
    return "\n".join(lines) + "\n"
