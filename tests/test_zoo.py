"""The rl_zoo3 configs and entry points: every YAML entry builds and trains, training saves a model that loads."""

import argparse
import inspect
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pytest
import torch as th
import yaml
from rl_zoo3 import exp_manager, get_saved_hyperparams
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER
from rl_zoo3.utils import ALGOS
from stable_baselines3 import SAC

from sb3_achgn import enjoy, train
from sb3_achgn.dyna import ACHGNDyna
from sb3_achgn.envs import SYSTEMS

SEVEN = [spec.env_id for spec in SYSTEMS.values()]
ENVS = [*SEVEN, "Pendulum-v1", "InvertedPendulum-v5", "InvertedDoublePendulum-v5"]
ALGO_NAMES = ["sac", "achgn_dyna"]
DYNA_KEYS = set(inspect.signature(ACHGNDyna.__init__).parameters) - set(inspect.signature(SAC.__init__).parameters)
# rl_zoo3's own keys, which it removes before calling the constructor.
ZOO_KEYS = {"n_timesteps", "policy"}
# Tiny budgets on top of the YAML, as `--hyperparams` would give them; the world model refits once at step 32,
# on windows short enough for the terminating MuJoCo tasks' random episodes.
TINY = {
    "learning_starts": 32, "model_learning_starts": 32, "model_train_freq": 32, "model_gradient_steps": 1,
    "model_batch_size": 4, "model_window": 2, "branches_per_step": 1, "gradient_steps": 1, "ensemble_size": 2,
    "n_elites": 2,
}  # fmt: skip


@pytest.fixture(autouse=True)
def one_thread():
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


def load_config(algo: str) -> dict:
    with open(train.config_file(algo)) as file:
        return yaml.safe_load(file)


def entry(algo: str, env_id: str) -> dict:
    return load_config(algo)[env_id]


def tiny(algo: str) -> dict:
    return TINY if algo == "achgn_dyna" else {"learning_starts": TINY["learning_starts"], "gradient_steps": 1}


def zoo_flags(log_folder: Path, n: int = 48, seed: int = 3) -> list[str]:
    hyperparams = [f"{key}:{value}" for key, value in TINY.items()]
    hyperparams.append("policy_kwargs:dict(net_arch=[32,32])")
    return ["-n", str(n), "--seed", str(seed), "--eval-freq", "-1", "--num-threads", "1", "-f", str(log_folder),
            "--verbose", "0", "--hyperparams", *hyperparams]  # fmt: skip


# -- the YAML files ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_configs_cover_exactly_the_required_envs(algo):
    assert train.config_file(algo) == train.ZOO_CONFIGS / f"{algo}.yml"
    assert set(load_config(algo)) == {"default", *ENVS}
    assert set(SEVEN) <= set(gym.registry)


@pytest.mark.parametrize("env_id", ["default", *ENVS])
def test_sac_parts_agree_and_keys_are_constructor_arguments(env_id):
    sac, dyna = entry("sac", env_id), entry("achgn_dyna", env_id)
    assert {key: value for key, value in dyna.items() if key not in DYNA_KEYS} == sac
    assert DYNA_KEYS & set(dyna) >= {"world_model", "world_model_kwargs", "real_ratio", "model_learning_starts"}
    assert isinstance(dyna["world_model_kwargs"], dict)  # a native mapping, not a string for eval
    assert set(sac) - ZOO_KEYS <= set(inspect.signature(SAC.__init__).parameters)
    assert set(dyna) - ZOO_KEYS <= set(inspect.signature(ACHGNDyna.__init__).parameters)


@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_budgets_are_numbers_and_learning_starts_1000(algo):
    config = load_config(algo)
    for env_id, hyperparams in config.items():
        assert isinstance(hyperparams["n_timesteps"], float | int), env_id  # "1e5" without !!float is a string
        starts = 250 if env_id == "Pendulum-v1" else 1000  # Pendulum-v1: its committed benchmark's settings
        assert hyperparams["learning_starts"] == starts
        assert hyperparams.get("model_learning_starts", starts) == starts
    assert all(1e5 <= config[env_id]["n_timesteps"] <= 3e5 for env_id in SEVEN)
    assert config["Pendulum-v1"]["n_timesteps"] == 5000


@pytest.mark.parametrize("env_id", ENVS)
@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_every_entry_builds_its_model_through_rl_zoo3_and_trains(algo, env_id, tmp_path):
    train.register()
    manager = ExperimentManager(
        argparse.Namespace(), algo, env_id, str(tmp_path), n_timesteps=40, eval_freq=-1, hyperparams=dict(tiny(algo)),
        seed=0, log_interval=-1, verbose=0, device="cpu", config=str(train.config_file(algo)),
    )  # fmt: skip
    model, _ = manager.setup_experiment()
    assert type(model) is ALGOS[algo]
    expected = {**entry(algo, env_id), **tiny(algo)}
    for key, value in expected.items():
        if key not in ZOO_KEYS | {"world_model"}:
            assert getattr(model, key) == value, key
    if algo == "achgn_dyna":
        assert model.world_model_name == expected["world_model"]
        config = model.world_model.config["kwargs"]
        built = config.get("member_kwargs", config)  # an ensemble's members carry the model's keywords
        assert {key: built[key] for key in expected["world_model_kwargs"]} == expected["world_model_kwargs"]
    manager.learn(model)
    assert model.num_timesteps == 40 and model._n_updates > 0
    if algo == "achgn_dyna":  # the world model was refit (held out, early-stopped) and imagination ran
        assert model.last_refit.steps >= 1 and model.world_model_trainer.total_steps >= 1
        assert model.last_imagination["imagined_transitions"] > 0


# -- the command lines ---------------------------------------------------------------------------------------------
def test_command_line_translation():
    config = str(train.config_file("achgn_dyna"))
    assert train.zoo_argv(["--algo", "achgn_dyna", "--env", "pendulum", "-n", "5"]) == [
        "--conf-file", config, "--algo", "achgn_dyna", "--env", "sb3_achgn/Pendulum-v0", "-n", "5",
    ]  # fmt: skip
    assert train.zoo_argv(["--algo=sac", "--env=Cart2Pole"])[1:] == [
        str(train.config_file("sac")), "--algo=sac", "--env=sb3_achgn/Cart2Pole-v0",
    ]  # fmt: skip
    mine = ["--algo", "achgn_dyna", "--env", "Pendulum-v1", "-conf", "mine.yml"]
    assert train.zoo_argv(mine) == mine  # a user's config file wins; Gymnasium ids pass through
    assert train.zoo_argv(["--algo", "tqc", "--env", "NotYetRegistered-v0"]) == [
        "--algo", "tqc", "--env", "NotYetRegistered-v0",
    ]  # fmt: skip


def test_optimize_sampler_is_registered_and_its_trials_convert_back():
    train.register()
    assert exp_manager.HYPERPARAMS_SAMPLER["achgn_dyna"] is train.sample_achgn_dyna_params
    raw = {
        "one_minus_gamma": 0.01, "batch_size_pow": 6, "learning_rate": 1e-3, "train_freq": 2, "tau": 0.01,
        "net_arch": "small", "real_ratio": 0.3, "rollout_horizon": 3, "model_train_freq": 100,
    }  # fmt: skip
    sampled = train.sample_achgn_dyna_params(optuna.trial.FixedTrial(raw), 1, 1, {"using_her_replay_buffer": False})
    assert sampled["real_ratio"] == 0.3 and sampled["rollout_horizon"] == 3 and sampled["batch_size"] == 64
    assert HYPERPARAMS_CONVERTER["achgn_dyna"](raw) == sampled  # what loading a study's best trial gives
    model = ACHGNDyna("MlpPolicy", "pendulum", world_model="dnn", **sampled)
    assert model.real_ratio == 0.3 and model.rollout_horizon == 3 and model.gradient_steps == 2


def test_train_entry_point_saves_a_model_that_loads_and_seeds_reproduce(tmp_path, capsys):
    logs = tmp_path / "logs"
    flags = ["--algo", "achgn_dyna", "--env", "pendulum", *zoo_flags(logs)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-m", "sb3_achgn.train", *flags], check=True, cwd=tmp_path, env=env)
    run = logs / "achgn_dyna" / "sb3_achgn-Pendulum-v0_1"
    saved, _ = get_saved_hyperparams(str(run / "sb3_achgn-Pendulum-v0"))  # rl_zoo3's config.yml, as enjoy reads it
    assert saved["world_model_kwargs"] == entry("achgn_dyna", "sb3_achgn/Pendulum-v0")["world_model_kwargs"]
    first = ACHGNDyna.load(run / "sb3_achgn-Pendulum-v0.zip", device="cpu")
    assert first.num_timesteps == 48 and first.world_model_name == "achgn"
    assert first.model_window == TINY["model_window"] and first.policy_kwargs["net_arch"] == [32, 32]
    obs = gym.make("sb3_achgn/Pendulum-v0").reset(seed=0)[0]
    action, _ = first.predict(obs, deterministic=True)
    assert action.shape == (1,) and np.all(np.abs(action) <= 1)

    train.main(flags)  # the same seed again, in this process: rl_zoo3 numbers the run _2
    second = ACHGNDyna.load(logs / "achgn_dyna" / "sb3_achgn-Pendulum-v0_2" / "sb3_achgn-Pendulum-v0.zip")
    for a, b in zip(first.policy.state_dict().values(), second.policy.state_dict().values(), strict=True):
        th.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(first.world_model.state_dict().values(), second.world_model.state_dict().values(), strict=True):
        th.testing.assert_close(a, b, rtol=0, atol=0)

    capsys.readouterr()
    enjoy.main(["--algo", "achgn_dyna", "--env", "pendulum", "-f", str(logs), "--exp-id", "1", "--no-render",
                "-n", "20", "--num-threads", "1"])  # fmt: skip
    assert f"Loading {run / 'sb3_achgn-Pendulum-v0.zip'}" in capsys.readouterr().out
