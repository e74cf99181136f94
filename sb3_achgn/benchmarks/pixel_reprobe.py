"""``python -m sb3_achgn.benchmarks.pixel_reprobe``: the linear probe of a pixel benchmark run's saved models, again.

A run of the pixel benchmark (:mod:`sb3_achgn.benchmarks.pixels`) saves its trained models under
``<run>/models/``. This rebuilds the run's frames from the protocol in its report, encodes them with each saved model
and fits the probe again, so that a probe column added after the run (``probe_r2_velocities_from_rates``, the
velocities that the probed positions and rates imply) can be read off it without training again. The columns the
run already holds are recomputed too and compared with it (``matches_run``): frames, encoder and probe are
deterministic, so a mismatch says the saved model or the code is not the run's. Models whose file is missing are
listed and skipped. Outputs in ``--output``: ``reprobe.csv``, ``reprobe.md`` / ``reprobe.json`` (each model's
scores per run, and their means over the seeds of a system and model).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import pandas as pd

from sb3_achgn.benchmarks.common import command_line, machine_info, machine_line, publish
from sb3_achgn.benchmarks.pixel_probes import PROBE_COLUMNS
from sb3_achgn.benchmarks.pixel_seeds import REPORT, STATIC
from sb3_achgn.benchmarks.pixels import PixelProtocol, model_file, probe_model, system_data, torch_settings
from sb3_achgn.utils.paths import default_output
from sb3_achgn.utils.tables import markdown_table
from sb3_achgn.world_models import load_world_model

PROG = "python -m sb3_achgn.benchmarks.pixel_reprobe"
MATCH_TOLERANCE = 1e-6
"""The largest difference between a recomputed probe score and the run's that still counts as the same."""


def reprobe_run(folder: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """The probe's scores of every saved model of the run in ``folder``, one row per system and model (with the
    run's seed and ``matches_run``), and the models whose file is missing.

    :raises ValueError: ``folder`` holds no pixel benchmark run.
    """
    path = Path(folder) / REPORT
    if not path.is_file():
        raise ValueError(f"{folder} holds no pixel benchmark run (no {REPORT}); pass its --output folder")
    report = json.loads(path.read_text())
    protocol = PixelProtocol(**report["protocol"])
    rows, missing = [], []
    torch_settings()
    for system, runs in pd.DataFrame(report["rows"]).groupby("system", sort=False):
        data = None
        for run_row in runs[runs["model"] != STATIC].to_dict("records"):
            saved = model_file(Path(folder), system, run_row["model"])
            if not saved.is_file():
                missing.append(str(saved))
                continue
            data = data or system_data(system, protocol)
            scores, _ = probe_model(system, load_world_model(saved), data)
            known = [column for column in PROBE_COLUMNS if column in run_row and not pd.isna(run_row[column])]
            matches = all(abs(scores[column] - run_row[column]) <= MATCH_TOLERANCE for column in known)
            rows.append(dict(run=str(folder), system=system, seed=protocol.seed, model=run_row["model"], **scores,
                             matches_run=matches))  # fmt: skip
    return rows, missing


def seed_means(table: pd.DataFrame) -> pd.DataFrame:
    """One row per system and model (in the order of ``table``): its seeds and each probe column's mean over them."""
    groups = table.groupby(["system", "model"], sort=False)
    means = groups[list(PROBE_COLUMNS)].mean()
    means.insert(0, "seeds", groups["seed"].agg(lambda seeds: " ".join(map(str, sorted(seeds)))))
    return means.reset_index()


def markdown(table: pd.DataFrame, missing: list[str], command: str, machine: dict[str, Any]) -> str:
    shown, means = table.copy(), seed_means(table)
    for column in PROBE_COLUMNS:
        shown[column] = shown[column].map(lambda value: f"{value:.3f}")
        means[column] = means[column].map(lambda value: f"{value:.3f}")
    skipped = "" if not missing else "Skipped (no saved model): " + ", ".join(f"`{path}`" for path in missing) + "\n\n"
    return (
        "# Pixel benchmark runs, probed again\n\n"
        f"`{command}`\n\n"
        "The probe of each saved model, refitted on the run's frames (rebuilt from its protocol). "
        "velocities_from_rates: R^2 of the velocities that the probed positions and rates imply (an angle's: "
        "cos q d(sin q)/dt - sin q d(cos q)/dt). matches_run: the columns the run holds are reproduced.\n\n"
        + markdown_table(shown[["system", "seed", "model", *PROBE_COLUMNS, "matches_run", "run"]])
        + "\n\nMeans over the seeds of each system and model:\n\n"
        + markdown_table(means[["system", "model", "seeds", *PROBE_COLUMNS]])
        + "\n\n"
        + skipped
        + machine_line(machine)
        + "\n"
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="output folders of pixel benchmark runs")
    parser.add_argument("--output", type=Path, default=None, help="folder (default: runs/pixel-reprobe-<time>)")
    args = parser.parse_args(argv)
    rows, missing = [], []
    try:
        for folder in args.runs:
            found, absent = reprobe_run(folder)
            rows += found
            missing += absent
    except ValueError as error:
        raise SystemExit(f"{PROG}: {error}") from None
    if not rows:
        raise SystemExit(f"{PROG}: none of the runs has a saved model (looked for {', '.join(missing)})")
    table = pd.DataFrame(rows)
    output = args.output or default_output("pixel-reprobe")
    output.mkdir(parents=True, exist_ok=True)
    table.to_csv(output / "reprobe.csv", index=False)
    command, machine = command_line("sb3_achgn.benchmarks.pixel_reprobe", argv), machine_info()
    report = {
        "command": command,
        "rows": table.to_dict("records"),
        "means": seed_means(table).to_dict("records"),
        "missing": missing,
        "machine": machine,
    }
    publish(output, "reprobe", report, markdown(table, missing, command, machine))
    differ = table.loc[~table["matches_run"], ["run", "model"]]
    if len(differ):
        listed = ", ".join(f"{row.model} in {row.run}" for row in differ.itertuples())
        print(f"{PROG}: the recomputed probe differs from the run's for {listed}: not the run's model or code")
    return report


if __name__ == "__main__":
    main()
