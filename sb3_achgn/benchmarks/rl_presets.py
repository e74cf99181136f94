"""What the RL benchmark runs: its presets, the algorithm specs (``crossq:achgn[real_ratio=0.2]``) and where each run
is written (docs/benchmarks.md, "Reinforcement-learning benchmark")."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sb3_achgn.envs.systems import SYSTEMS
from sb3_achgn.envs.thresholds import RETURN_THRESHOLDS
from sb3_achgn.utils.cli import parse_keyword_call
from sb3_achgn.world_models import WORLD_MODELS
from sb3_achgn.world_models.pixels import PIXEL_WORLD_MODELS

#: Return thresholds for "steps to threshold" (override with ``--threshold system=value``), by short name or id.
THRESHOLDS: dict[str, float] = {key: value for key, value in RETURN_THRESHOLDS.items() if "/" not in key}
DYNA_MODELS = ("achgn", "achgn_star", "dnn", "lnn", "hgn")
BASE_AGENTS = {"sac": "SAC", "crossq": "CrossQ", "tqc": "TQC"}
"""The model-free agents, by their names here and their labels."""
DYNA_AGENTS = {"sac": "ACHGNDyna", "crossq": "ACHGNDynaCrossQ", "tqc": "ACHGNDynaTQC"}
"""The Dyna class over each of them (sb3_achgn.dyna)."""
ORACLE = "oracle"
"""In the place of a world model (``oracle``, ``crossq:oracle``): the Dyna imagining through the true dynamics
(:class:`sb3_achgn.dyna.oracle.TrueDynamicsModelEnv`), the bound on what any world model adds to that Dyna."""
ORACLE_SETTINGS = {"world_model": "dnn_residual", "ensemble_size": 1, "n_elites": 1, "model_gradient_steps": 1}
"""The oracle Dyna's world model: refit (a refit starts imagination) at the least cost, never predicted with."""
DREAMER = "dreamer"
"""The family of ACHGNDreamer (sb3_achgn.dreamer): ``dreamer:<world model>``, which has no model-free base."""


@dataclass(frozen=True)
class RLPreset:
    """A budget of the RL benchmark; every field can be overridden on the command line."""

    systems: tuple[str, ...]
    """Systems (short names) or Gymnasium ids."""
    algos: tuple[str, ...]
    """``sac``/``crossq``/``tqc``, world-model names (ACHGNDyna), ``crossq:<model>`` / ``tqc:<model>`` and
    ``dreamer:<model>`` (ACHGNDreamer), each optionally with keywords in brackets."""
    seeds: tuple[int, ...]
    """One run per seed and (system, algorithm)."""
    timesteps: int
    """Environment steps per run (systems not in ``system_timesteps``)."""
    eval_freq: int
    """Environment steps between evaluations."""
    eval_episodes: int
    """Deterministic evaluation episodes per evaluation."""
    learning_starts: int = 1000
    """Random steps before SAC (and the world model) start training."""
    max_episode_steps: int | None = None
    """Shorter episodes than the env's own (None: the env's)."""
    sac_kwargs: dict[str, Any] = field(default_factory=dict)
    """Agent keywords shared by every algorithm (each Dyna agent is its base agent plus its own; the Dreamer takes
    them too: ``gradient_steps``, ``policy_kwargs``, ``batch_size`` ...)."""
    dyna_kwargs: dict[str, Any] = field(default_factory=dict)
    """ACHGNDyna keywords for every Dyna algorithm."""
    dreamer_kwargs: dict[str, Any] = field(default_factory=dict)
    """ACHGNDreamer keywords for every ``dreamer:<model>`` algorithm."""
    system_timesteps: dict[str, int] = field(default_factory=dict)
    """Per-system budgets that replace ``timesteps`` (every algorithm of a system gets the same)."""
    frame_size: int | None = None
    """Observe the systems through stacks of 3 rendered frames of this size (``make_pixel_env``): every agent then
    runs SB3's ``CnnPolicy`` with :class:`~sb3_achgn.dyna.pixels.PixelFeatures`, and the Dyna a pixel world model
    (``pixel_achgn``, ...). None: state observations."""

    def steps_for(self, system: str) -> int:
        """The environment steps of each run on ``system``."""
        return int(self.system_timesteps.get(system, self.timesteps))


#: The preset fields that shape one run besides its budget (recorded in its JSON; a resume must match them).
RUN_SETTINGS = (
    "eval_freq", "eval_episodes", "learning_starts", "max_episode_steps", "sac_kwargs", "dyna_kwargs", "dreamer_kwargs",
    "frame_size",
)  # fmt: skip
#: Settings added after runs were first recorded, with the value that those runs had.
LATER_SETTINGS: dict[str, Any] = {"dreamer_kwargs": {}, "frame_size": None}


PRESETS: dict[str, RLPreset] = {
    # A few hundred steps on short episodes: the benchmark's own test.
    "smoke": RLPreset(
        systems=("pendulum",), algos=("sac", "achgn"), seeds=(0,), timesteps=400, eval_freq=200, eval_episodes=1,
        learning_starts=100, max_episode_steps=100,
        dyna_kwargs={
            "model_train_freq": 100, "model_gradient_steps": 5, "branches_per_step": 4, "ensemble_size": 2,
            "n_elites": 2,
        },
    ),
    # This machine (2 cores): three of the seven systems, the paper's algorithms, three seeds. The swing-up
    # pendulum learns nothing in 10k steps, so it gets 20k; reacher and cartpole get 10k (27 runs: about 1 h 40 min).
    "cpu": RLPreset(
        systems=("pendulum", "reacher", "cartpole"), algos=("sac", "achgn", "dnn"), seeds=(0, 1, 2),
        timesteps=10_000, eval_freq=2500, eval_episodes=3, system_timesteps={"pendulum": 20_000},
    ),
    # The paper's scale (a GPU and days): every system and every world model.
    "paper": RLPreset(
        systems=tuple(SYSTEMS), algos=("sac", *DYNA_MODELS), seeds=(0, 1, 2, 3, 4), timesteps=250_000,
        eval_freq=5000, eval_episodes=10,
    ),
    # The pendulum seen through 32 x 32 frames (3 stacked): SAC against ACHGNDyna with the pixel AC-HGN, both at 1
    # update per step on batches of 64 (a CPU update of the CNNs costs about 50 ms). The pixel model is refit
    # every 1000 steps for at most 500 steps of 16 windows (its gradient step costs about 60 ms), on at most 2000
    # windows (float frames: 170 MB); 10 branches per step, since every imagined transition is a 9-kB stack.
    "pixels-cpu": RLPreset(
        systems=("pendulum",), algos=("sac", "pixel_achgn"), seeds=(0, 1, 2), timesteps=20_000, eval_freq=2500,
        eval_episodes=3, frame_size=32, sac_kwargs={"batch_size": 64, "buffer_size": 20_000},
        dyna_kwargs={
            "ensemble_size": 1, "n_elites": 1, "model_train_freq": 1000, "model_gradient_steps": 500,
            "model_batch_size": 16, "model_max_windows": 2000, "branches_per_step": 10, "imagined_buffer_steps": 250,
        },
    ),
}  # fmt: skip


def split_algo(name: str) -> tuple[str, str | None]:
    """The base agent (or ``dreamer``) and the world model: ``"crossq:achgn"`` -> ``("crossq", "achgn")``,
    ``"achgn"`` -> ``("sac", "achgn")``, ``"tqc"`` -> ``("tqc", None)``, ``"dreamer:lnn"`` -> ``("dreamer", "lnn")``."""
    base, sep, world = name.partition(":")
    if not sep and base not in BASE_AGENTS:
        base, world = "sac", name
    known = base in BASE_AGENTS or (base == DREAMER and world)
    worlds = {**WORLD_MODELS, **PIXEL_WORLD_MODELS, **({} if base == DREAMER else {ORACLE: None})}
    if not known or (world and world not in worlds) or (sep and not world):
        raise ValueError(
            f"unknown algorithm {name!r}: use {', '.join(BASE_AGENTS)}, a world-model name ({', '.join(WORLD_MODELS)};"
            f" on frames {', '.join(PIXEL_WORLD_MODELS)}) for ACHGNDyna, crossq:<world model> / tqc:<world model>,"
            f" dreamer:<world model> for ACHGNDreamer, or {ORACLE} (crossq:{ORACLE}, ...) for the Dyna imagining"
            " through the true dynamics"
        )
    return base, world or None


def parse_algo(spec: str) -> tuple[str, dict[str, Any]]:
    """``"achgn[rollout_horizon=5]"`` -> ``("achgn", {"rollout_horizon": 5})``: the KEY=VALUE items of the
    project's other flags (:func:`sb3_achgn.utils.cli.parse_assignments`), comma-separated."""
    name, kwargs = parse_keyword_call(spec, "algorithm", r"[A-Za-z0-9_]+(?::[A-Za-z0-9_]+)?")
    split_algo(name)  # an unknown name fails here
    return name, kwargs or {}


def algo_label(spec: str) -> str:
    """A reader's name: ``"crossq:achgn[real_ratio=0.2]"`` -> ``"ACHGNDynaCrossQ-achgn[real_ratio=0.2]"``,
    ``"dreamer:lnn"`` -> ``"ACHGNDreamer-lnn"``."""
    name, _ = parse_algo(spec)
    base, world = split_algo(name)
    agent = "ACHGNDreamer" if base == DREAMER else DYNA_AGENTS.get(base)
    label = BASE_AGENTS[base] if world is None else f"{agent}-{world}"
    return label + (spec[spec.index("[") :].strip() if "[" in spec else "")


def slug(text: str) -> str:
    """A folder name for a system or an algorithm spec (finished runs are found by it: keep it stable)."""
    return re.sub(r"[^A-Za-z0-9_.=+-]+", "-", text).strip("-")


def run_path(output: Path, system: str, algo: str, seed: int) -> Path:
    """``<output>/runs/<system>/<algo>/seed<k>``, to which ``.csv`` and ``.json`` are appended."""
    return output / "runs" / slug(system) / slug(algo) / f"seed{seed}"
