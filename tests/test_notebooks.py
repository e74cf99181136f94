"""The notebooks execute on tiny budgets (``SB3_ACHGN_SMOKE=1``), produce sensible results, and are committed clean.

Each notebook runs in a fresh ``python3`` kernel of this interpreter with a temporary folder as its working
directory, so the files it writes (under ``runs/``) land there. A notebook that leaves a dict ``summary`` of its
results is checked further: every number in it must be finite, and the two notebooks written with this test have
their own checks below. Any other notebook in ``notebooks/`` is executed as well.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient
from PIL import Image

NOTEBOOKS = sorted((Path(__file__).parents[1] / "notebooks").glob("*.ipynb"))
CELL_TIMEOUT_S = 300  # a bound for a loaded machine; each cell takes seconds on tiny budgets
SUMMARY_CELL = 'import json\nprint(json.dumps(globals().get("summary"), default=str))'


def execute(path: Path, cwd: Path) -> Any:
    """Run the notebook in ``cwd`` and return its ``summary`` (None if it defines none)."""
    notebook = nbformat.read(path, as_version=4)
    notebook.cells.append(nbformat.v4.new_code_cell(SUMMARY_CELL))
    client = NotebookClient(
        notebook, timeout=CELL_TIMEOUT_S, kernel_name="python3", resources={"metadata": {"path": str(cwd)}}
    )
    client.execute()  # raises CellExecutionError, with the cell and its traceback, on any error
    stdout = "".join(output.get("text", "") for output in notebook.cells[-1].outputs if output.output_type == "stream")
    return json.loads(stdout)


def numbers(value: Any) -> Iterator[float]:
    if isinstance(value, dict):
        for item in value.values():
            yield from numbers(item)
    elif isinstance(value, list):
        for item in value:
            yield from numbers(item)
    elif isinstance(value, int | float) and not isinstance(value, bool):
        yield float(value)


def check_image(path: Path) -> np.ndarray:
    """An image that opens and is not blank; returns its first frame as an array."""
    assert path.is_file(), f"{path} was not written"
    with Image.open(path) as image:
        pixels = np.asarray(image.convert("RGB"))
    assert pixels.ndim == 3 and min(pixels.shape[:2]) > 50
    assert pixels.std() > 1.0, f"{path} is blank"
    return pixels


def check_quickstart(summary: dict[str, Any], cwd: Path) -> None:
    episode_steps = 100  # the smoke budget's episodes; rewards are in [0, 1] per step
    for key in ("eval_returns", "random_returns"):
        assert len(summary[key]) >= 1
        assert all(0.0 <= r <= episode_steps for r in summary[key]), summary[key]
    assert summary["frames"] == 11  # the reset frame and 10 steps
    curve, gif = (cwd / name for name in summary["files"])
    check_image(curve)
    frame = check_image(gif)
    assert frame.shape == (180, 240, 3)
    with Image.open(gif) as image:
        assert 1 < image.n_frames <= summary["frames"]  # Pillow merges identical consecutive frames
    evaluations = np.load(cwd / "runs" / "quickstart" / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [100, 200]
    assert np.all(np.isfinite(evaluations["results"]))


def check_world_models(summary: dict[str, Any], cwd: Path) -> None:
    models = {"achgn", "achgn_paper", "dnn"}
    assert set(summary["test_mae"]) == models
    assert all(mae > 0 for mae in summary["test_mae"].values())
    horizon, obs_dim = 32, 3  # the smoke budget's open-loop horizon; the pendulum's (cos, sin, velocity)
    assert summary["prediction_shapes"] == {name: [horizon + 1, obs_dim] for name in models}
    # Spearman's rho of each Hamiltonian model's H; NaN if a model's H came out constant over the trajectories.
    assert set(summary["energy_correlation"]) == {"achgn", "achgn_paper"}
    assert all(np.isfinite(rho) for rho in summary["energy_correlation"].values())
    # The default's action force vanishes at zero action; the paper's form is free to learn gravity there.
    assert summary["zero_action_force"]["achgn"] == 0.0 < summary["zero_action_force"]["achgn_paper"]
    for name in summary["files"]:
        check_image(cwd / name)


CHECKS: dict[str, Callable[[dict[str, Any], Path], None]] = {
    "01_quickstart.ipynb": check_quickstart,
    "02_world_models.ipynb": check_world_models,
}


def test_the_notebooks_are_found():
    assert set(CHECKS) <= {path.name for path in NOTEBOOKS}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda path: path.name)
def test_committed_without_outputs(path: Path):
    notebook = nbformat.read(path, as_version=4)
    nbformat.validate(notebook)
    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    assert code, f"{path.name} has no code"
    dirty = [i for i, cell in enumerate(code) if cell.outputs or cell.execution_count is not None]
    assert not dirty, f"{path.name}: code cells {dirty} have outputs or execution counts; clear them before committing"
    assert 'os.environ.get("SB3_ACHGN_SMOKE") == "1"' in code[0].source, "the first code cell must read SMOKE"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda path: path.name)
def test_executes(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("SB3_ACHGN_SMOKE", "1")  # the kernel inherits the environment
    summary = execute(path, tmp_path)
    if summary is None:
        assert path.name not in CHECKS, f"{path.name} defines no `summary`"
        return
    values = list(numbers(summary))
    assert all(math.isfinite(value) for value in values), summary
    if path.name in CHECKS:
        CHECKS[path.name](summary, tmp_path)
