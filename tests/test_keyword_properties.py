"""A property over the agents' numeric keywords (hypothesis): every value is either refused at construction with a
message that names the keyword, or accepted, and then the agent trains a few dozen steps with finite losses and
finite weights. The values drawn run past each keyword's bounds (0, negatives, NaN, infinities, bools, floats where
an int goes); the valid ranges are small enough that a few dozen steps stay fast."""

import math
import re

import pytest
import torch as th
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import KVWriter, Logger

from sb3_achgn.dreamer import ACHGNDreamer
from sb3_achgn.dyna import ACHGNDyna

pytestmark = pytest.mark.usefixtures("one_thread")

SPECIAL = st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -1.0, True])


def ints(least: int, most: int) -> st.SearchStrategy:
    """Integers past ``least``'s side too, a float and a bool among them."""
    return st.one_of(st.integers(least - 3, most), st.sampled_from([2.0, True]))


def floats(least: float, most: float) -> st.SearchStrategy:
    # no subnormals: a test before this one may have set torch's flush-denormal mode (the pixel benchmark does)
    return st.one_of(st.floats(least, most, allow_subnormal=False), SPECIAL)


SHARED = {  # the base agent's and the world model's
    "batch_size": ints(1, 64), "gradient_steps": ints(-1, 3), "learning_starts": ints(0, 40),
    "buffer_size": st.one_of(ints(1, 64), st.sampled_from([1000, 10**6])), "train_freq": ints(1, 8),
    "learning_rate": st.one_of(floats(-1e-2, 1e-2), st.just(lambda progress: 3e-4 * progress)),
    "gamma": floats(-0.5, 1.5), "ensemble_size": ints(1, 3), "n_elites": ints(1, 3), "model_train_freq": ints(1, 40),
    "model_gradient_steps": ints(1, 6), "model_batch_size": ints(1, 32), "model_window": ints(1, 40),
    "model_min_window": st.one_of(st.none(), ints(1, 6)), "model_learning_starts": ints(0, 60),
    "model_learning_rate": st.one_of(st.none(), floats(-1e-2, 1e-2)), "model_patience": ints(0, 4),
    "model_eval_every": ints(1, 8), "model_holdout_fraction": floats(-0.5, 1.5), "model_max_windows": ints(1, 200),
    "model_refit_patience": st.one_of(st.none(), ints(0, 4)),
}  # fmt: skip
KEYWORDS = {
    ACHGNDyna: {
        **SHARED, "tau": floats(-0.5, 1.5), "ent_coef": st.one_of(floats(-0.5, 1.0), st.sampled_from(["auto_0.5",
        "auto_-1", "fixed"])), "target_update_interval": ints(1, 8), "rollout_freq": ints(1, 30),
        "branches_per_step": ints(1, 8), "rollout_horizon": ints(1, 6), "imagined_buffer_steps": ints(1, 60),
        "real_ratio": floats(-0.5, 1.5), "clip_sigma": floats(-1.0, 20.0),
        "max_disagreement": st.one_of(st.none(), floats(-1.0, 5.0)), "branch_starts_fraction": floats(-0.5, 1.5),
    },
    ACHGNDreamer: {
        **SHARED, "return_lambda": floats(-0.5, 1.5), "imagination_horizon": ints(1, 5),
        "entropy_coef": floats(-1.0, 1.0), "target_update_interval": ints(1, 50), "max_grad_norm": floats(-1.0, 200.0),
    },
}  # fmt: skip
BASE = {  # a few dozen steps: random ones, a refit, imagination, updates
    ACHGNDyna: {
        "learning_starts": 20, "batch_size": 32, "gradient_steps": 1, "model_learning_starts": 40,
        "model_train_freq": 20, "model_gradient_steps": 3, "model_eval_every": 3, "model_batch_size": 8,
        "branches_per_step": 2, "rollout_freq": 10, "rollout_horizon": 2, "imagined_buffer_steps": 20,
        "ensemble_size": 1, "n_elites": 1, "world_model": "dnn", "policy_kwargs": {"net_arch": [16]}, "seed": 0,
    },
    ACHGNDreamer: {
        "learning_starts": 40, "batch_size": 8, "model_train_freq": 20, "model_gradient_steps": 3,
        "model_eval_every": 3, "imagination_horizon": 2, "world_model": "dnn", "policy_kwargs": {"net_arch": [16]},
        "seed": 0,
    },
}  # fmt: skip
STEPS = 70


class Recorder(KVWriter):
    """Every value SB3's logger writes, dump by dump."""

    def __init__(self) -> None:
        self.dumps: list[dict] = []

    def write(self, key_values: dict, key_excluded: dict, step: int = 0) -> None:
        self.dumps.append(dict(key_values))


def overrides(cls: type) -> st.SearchStrategy:
    """One or two of ``cls``'s numeric keywords with values drawn for each."""
    names = st.lists(st.sampled_from(sorted(KEYWORDS[cls])), min_size=1, max_size=2, unique=True)
    return names.flatmap(lambda chosen: st.fixed_dictionaries({name: KEYWORDS[cls][name] for name in chosen}))


def check(cls: type, drawn: dict) -> None:
    env = make_vec_env("sb3_achgn/Pendulum-v0", n_envs=1, seed=0, env_kwargs={"max_episode_steps": 30})
    try:
        model = cls("MlpPolicy", env, **{**BASE[cls], **drawn})
    except ValueError as error:
        named = [name for name in drawn if re.search(rf"(?<!\w){name}(?!\w)", str(error))]  # not within another
        assert named, f"{drawn}: refused without naming the keyword: {error}"
        return
    recorder = Recorder()
    model.set_logger(Logger(None, [recorder]))
    model.learn(STEPS, log_interval=1)
    model.logger.dump(model.num_timesteps)
    losses = {key: value for dump in recorder.dumps for key, value in dump.items() if "loss" in key}
    assert all(math.isfinite(value) for value in losses.values()), f"{drawn}: {losses}"
    assert all(th.isfinite(parameter).all() for parameter in model.policy.parameters()), drawn
    assert model.num_timesteps >= STEPS  # in whole train_freq rounds


FAST = settings(
    max_examples=50, deadline=None, derandomize=True, database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)  # fmt: skip
"""Derandomized (the same examples every run: no flaky test) and without a database (nothing written)."""


@FAST
@given(drawn=overrides(ACHGNDyna))
def test_every_dyna_keyword_value_trains_or_is_refused_by_name(drawn):
    check(ACHGNDyna, drawn)


@FAST
@given(drawn=overrides(ACHGNDreamer))
def test_every_dreamer_keyword_value_trains_or_is_refused_by_name(drawn):
    check(ACHGNDreamer, drawn)
