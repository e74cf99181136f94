"""What every benchmark report carries: the machine, the library versions and the command line."""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markdown import Markdown

_PACKAGES = ("sb3-achgn", "numpy", "mujoco", "gymnasium", "torch", "stable-baselines3")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict[str, Any]:
    """The machine a benchmark ran on, for its report."""
    versions = {}
    for package in _PACKAGES:
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "cpu": cpu_model(),
        "cores": cores,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
    }


def command_line(module: str, argv: list[str] | None) -> str:
    args = sys.argv[1:] if argv is None else argv
    return shlex.join(["python", "-m", module, *args])


def write_report(output: Path, name: str, report: dict[str, Any], markdown: str) -> tuple[Path, Path]:
    """Write ``<name>.json`` and ``<name>.md`` into ``output``."""
    output.mkdir(parents=True, exist_ok=True)
    json_path, md_path = output / f"{name}.json", output / f"{name}.md"
    json_path.write_text(json.dumps(report, indent=2) + "\n")
    md_path.write_text(markdown)
    return json_path, md_path


def publish(output: Path, name: str, report: dict[str, Any], markdown: str) -> Path:
    """Write the report (:func:`write_report`), print its Markdown to the console and say where it went."""
    json_path, _ = write_report(output, name, report, markdown)
    console = Console()
    console.print(Markdown(markdown))
    console.print(f"Written to [bold]{json_path.parent}[/bold]")
    return json_path


def machine_line(machine: dict[str, Any]) -> str:
    versions = ", ".join(f"{k} {v}" for k, v in machine["versions"].items() if v)
    return f"Machine: {machine['cpu']}, {machine['cores']} cores, Python {machine['python']}; {versions}."
