"""The speed benchmark's forms section on a tiny budget: variants with keywords, ratios to the first, the report."""

import json

import pytest

from sb3_achgn.benchmarks import speed
from sb3_achgn.benchmarks.form_speed import parse_variant

VARIANTS = ["achgn", "achgn_mech[integrator='euler',shared_trunk=False]", "achgn_coords"]


def test_a_variant_is_a_registry_name_with_keywords():
    assert parse_variant("achgn_mech[integrator='euler',metric_bound=2.0]") == (
        "achgn_mech",
        {"integrator": "euler", "metric_bound": 2.0},
    )
    assert parse_variant("lnn") == ("lnn", {})
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_variant("achgn[integrator]")


def test_the_forms_report_times_each_variant_against_the_first(tmp_path):
    argv = ["--only", "forms", "--form-variants", ";".join(VARIANTS), "--form-system", "pendulum"]
    argv += ["--form-batch", "4", "--form-unroll", "3", "--form-iterations", "1", "--repeats", "2"]
    report = speed.main([*argv, "--output", str(tmp_path)])["forms"]
    assert list(report["ms_per_step"]) == VARIANTS and report["ratio"]["achgn"] == 1.0
    for variant in VARIANTS:
        assert len(report["runs"][variant]) == 2 and report["ms_per_step"][variant] > 0
        assert report["ratio"][variant] == pytest.approx(
            report["ms_per_step"][variant] / report["ms_per_step"]["achgn"]
        )
    markdown = (tmp_path / "speed.md").read_text()
    assert f"| `{VARIANTS[1]}` |" in markdown and "ratio to achgn" in markdown
    assert json.loads((tmp_path / "speed.json").read_text())["forms"]["settings"]["reference"] == "achgn"
