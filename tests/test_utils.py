"""The lowest layer's helpers: report tables, the command lines' one override syntax, progress on a terminal."""

import io
import re
import sys
from dataclasses import dataclass

import pandas as pd
import pytest

from sb3_achgn.utils.cli import format_assignments, parse_assignments, parse_keyword_call, preset_cli
from sb3_achgn.utils.progress import PROGRESS_VARIABLE, show_progress
from sb3_achgn.utils.tables import markdown_table


def test_markdown_table_keeps_cells_as_they_are():
    frame = pd.DataFrame({"system": ["pendulum"], "ms/step": ["1.50"]})  # no number parsing: 1.50 stays 1.50
    assert markdown_table(frame) == "| system   | ms/step   |\n|:---------|:----------|\n| pendulum | 1.50      |\n"
    indexed = pd.DataFrame({"mae": ["0.1"]}, index=pd.Index(["dnn"], name="model"))
    assert markdown_table(indexed, index=True, align=("left", "right")).splitlines()[1] == "|:--------|------:|"
    with pytest.raises(ValueError, match="2 alignments for 1 columns"):
        markdown_table(frame[["system"]], align=("left", "right"))


def test_assignments_are_python_literals_and_round_trip():
    items = ["rollout_horizon=5", "real_ratio=0.25", "net_arch=[64, 64]", "activation=relu", "lr=None"]
    parsed = parse_assignments(items)
    assert parsed == {"rollout_horizon": 5, "real_ratio": 0.25, "net_arch": [64, 64], "activation": "relu", "lr": None}
    assert parse_assignments(format_assignments(parsed)) == parsed
    for bad in ("rollout_horizon", "=5"):
        with pytest.raises(ValueError, match="write KEY=VALUE"):
            parse_assignments([bad])


def test_a_name_with_keywords_in_brackets():
    """The one ``name[key=value,...]`` syntax of the benchmarks' algorithms, models and speed variants."""
    assert parse_keyword_call("lnn", "model") == ("lnn", None)
    assert parse_keyword_call(" lnn[] ", "model") == ("lnn", {})
    assert parse_keyword_call("achgn_mech[hamiltonian_sizes=(96, 96),integrator='euler']", "model") == (
        "achgn_mech",
        {"hamiltonian_sizes": (96, 96), "integrator": "euler"},
    )
    pattern = r"[a-z]+(?::[a-z]+)?"
    assert parse_keyword_call("crossq:lnn[real_ratio=0.5]", "algorithm", pattern) == ("crossq:lnn", {"real_ratio": 0.5})
    for bad in ("lnn[a=1", "crossq:lnn", "l nn"):
        with pytest.raises(ValueError, match=re.escape(f"cannot read the model {bad!r}: write a name")):
            parse_keyword_call(bad, "model")
    with pytest.raises(ValueError, match="'integrator': write KEY=VALUE"):
        parse_keyword_call("achgn_mech[integrator]", "model")


@dataclass
class Budget:
    """A toy preset."""

    preset: str = "small"
    """Its name."""
    steps: int = 10
    """Gradient steps."""
    shuffle: bool = False
    """Shuffle the data."""


PRESETS = {"small": Budget(), "large": Budget(preset="large", steps=1000)}


def test_a_preset_gives_the_defaults_and_a_flag_changes_one_field():
    assert preset_cli(Budget, PRESETS, "small", [], "prog", "") == ("small", Budget())
    name, parsed = preset_cli(Budget, PRESETS, "small", ["--preset", "large", "--shuffle"], "prog", "")
    assert name == "large" and parsed == Budget(preset="large", steps=1000, shuffle=True)
    assert preset_cli(Budget, PRESETS, "small", ["--steps", "7"], "prog", "")[1].steps == 7
    with pytest.raises(SystemExit, match="unknown preset 'huge'; choose among small, large"):
        preset_cli(Budget, PRESETS, "small", ["--preset", "huge"], "prog", "")


def test_progress_bars_follow_the_terminal_unless_told(monkeypatch):
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    monkeypatch.delenv(PROGRESS_VARIABLE, raising=False)
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # a log file
    assert show_progress() is False
    monkeypatch.setenv(PROGRESS_VARIABLE, "1")
    assert show_progress() is True
    monkeypatch.setattr(sys, "stderr", Terminal())
    monkeypatch.setenv(PROGRESS_VARIABLE, "off")
    assert show_progress() is False
    monkeypatch.delenv(PROGRESS_VARIABLE)
    assert show_progress() is True
