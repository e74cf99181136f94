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
from sb3_contrib import TQC, CrossQ
from stable_baselines3 import SAC

from sb3_achgn import enjoy, train
from sb3_achgn.dreamer import ACHGNDreamer
from sb3_achgn.dyna import ACHGNDyna, ACHGNDynaTQC, DynaMixin
from sb3_achgn.envs import SYSTEMS

ROOT = Path(__file__).resolve().parents[1]
SEVEN = [spec.env_id for spec in SYSTEMS.values()]
ENVS = [*SEVEN, "Pendulum-v1", "InvertedPendulum-v5", "InvertedDoublePendulum-v5"]
# Each Dyna agent's rl_zoo3 name and the model-free agent it is built on.
BASES = {"achgn_dyna": "sac", "achgn_dyna_crossq": "crossq", "achgn_dyna_tqc": "tqc"}
BASE_CLASSES = {"sac": SAC, "crossq": CrossQ, "tqc": TQC}
ALGO_NAMES = ["sac", "achgn_dyna", "crossq", "achgn_dyna_crossq", "tqc", "achgn_dyna_tqc"]
DYNA_KEYS = DynaMixin.keywords() - {"_init_setup_model"}
# rl_zoo3's own keys, which it removes before calling the constructor.
ZOO_KEYS = {"n_timesteps", "policy"}
# Tiny budgets on top of the YAML, as `--hyperparams` would give them; the world model refits once at step 32,
# on windows short enough for the terminating MuJoCo tasks' random episodes.
TINY = {
    "learning_starts": 32, "model_learning_starts": 32, "model_train_freq": 32, "model_gradient_steps": 1,
    "model_batch_size": 4, "model_window": 2, "branches_per_step": 1, "gradient_steps": 1, "ensemble_size": 2,
    "n_elites": 2,
}  # fmt: skip


pytestmark = pytest.mark.usefixtures("one_thread")


def load_config(algo: str) -> dict:
    with open(train.config_file(algo)) as file:
        return yaml.safe_load(file)


def entry(algo: str, env_id: str) -> dict:
    return load_config(algo)[env_id]


def tiny(algo: str) -> dict:
    return TINY if algo in BASES else {"learning_starts": TINY["learning_starts"], "gradient_steps": 1}


def zoo_entry(algo: str, env_id: str) -> dict:
    """rl_zoo3's own hyperparameters of ``algo`` for ``env_id``."""
    with open(Path(exp_manager.__file__).parent / "hyperparams" / f"{algo}.yml") as file:
        return yaml.safe_load(file)[env_id]


def zoo_flags(log_folder: Path, n: int = 48, seed: int = 3) -> list[str]:
    hyperparams = [f"{key}:{value}" for key, value in TINY.items()]
    hyperparams.append("policy_kwargs:dict(net_arch=[32,32])")
    return ["-n", str(n), "--seed", str(seed), "--eval-freq", "-1", "--num-threads", "1", "-f", str(log_folder),
            "--verbose", "0", "--hyperparams", *hyperparams]  # fmt: skip


# -- the YAML files ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_configs_cover_exactly_the_required_envs(algo):
    assert train.config_file(algo) == train.zoo_configs_dir() / f"{algo}.yml" == ROOT / "zoo_configs" / f"{algo}.yml"
    assert set(load_config(algo)) == {"default", *ENVS}
    assert set(SEVEN) <= set(gym.registry)


@pytest.mark.parametrize("env_id", ["default", *ENVS])
@pytest.mark.parametrize("algo", list(BASES))
def test_agent_parts_agree_and_keys_are_constructor_arguments(algo, env_id):
    base, dyna = entry(BASES[algo], env_id), entry(algo, env_id)
    assert {key: value for key, value in dyna.items() if key not in DYNA_KEYS} == base
    assert DYNA_KEYS & set(dyna) >= {"world_model", "world_model_kwargs", "real_ratio", "model_learning_starts"}
    assert isinstance(dyna["world_model_kwargs"], dict)  # a native mapping, not a string for eval
    assert set(base) - ZOO_KEYS <= set(inspect.signature(BASE_CLASSES[BASES[algo]].__init__).parameters)
    # the Dyna part is the same for every base agent
    sac_dyna = entry("achgn_dyna", env_id)
    assert {key: dyna[key] for key in DYNA_KEYS & set(dyna)} == {
        key: sac_dyna[key] for key in DYNA_KEYS & set(sac_dyna)
    }


@pytest.mark.parametrize("algo", ["crossq", "tqc"])
def test_crossq_and_tqc_entries_are_rl_zoo3s_own(algo):
    config = load_config(algo)
    # rl_zoo3's entry, with the agent's own 100 random steps written out (the file's default says 1000)
    own = {**zoo_entry(algo, "default"), **zoo_entry(algo, "Pendulum-v1"), "learning_starts": 100}
    assert config["Pendulum-v1"] == own
    assert {key: value for key, value in config["default"].items() if key != "learning_starts"} == zoo_entry(
        algo, "default"
    )


@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_budgets_are_numbers_and_learning_starts_1000(algo):
    config = load_config(algo)
    for env_id, hyperparams in config.items():
        assert isinstance(hyperparams["n_timesteps"], float | int), env_id  # "1e5" without !!float is a string
        sac_family = algo in ("sac", "achgn_dyna")
        if env_id != "Pendulum-v1":
            assert hyperparams["learning_starts"] == hyperparams.get("model_learning_starts", 1000) == 1000, env_id
        elif sac_family:  # Pendulum-v1: the committed SAC benchmark's settings
            assert hyperparams["learning_starts"] == hyperparams.get("model_learning_starts", 250) == 250
        else:  # rl_zoo3's Pendulum-v1 entry: the agent's own 100 random steps; the Dyna's first refit at 250
            assert hyperparams["learning_starts"] == 100 and hyperparams.get("model_learning_starts", 250) == 250
    assert all(1e5 <= config[env_id]["n_timesteps"] <= 3e5 for env_id in SEVEN)
    assert config["Pendulum-v1"]["n_timesteps"] == (5000 if algo in ("sac", "achgn_dyna") else 20_000)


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
        if key == "policy_kwargs":  # rl_zoo3 evaluates the string; the agent adds its own keys (use_sde)
            built = {name: model.policy_kwargs[name] for name in eval(value)}
            assert built == eval(value)
        elif key not in ZOO_KEYS | {"world_model"}:
            built = getattr(model, key)
            assert (built(1.0) if callable(built) else built) == value, key  # rl_zoo3 makes rates schedules
    if algo in BASES:
        assert model.world_model_name == expected["world_model"]
        config = model.world_model.config["kwargs"]
        built = config.get("member_kwargs", config)  # an ensemble's members carry the model's keywords
        assert {key: built[key] for key in expected["world_model_kwargs"]} == expected["world_model_kwargs"]
    manager.learn(model)
    assert model.num_timesteps == 40 and model._n_updates > 0
    if algo in BASES:  # the world model was refit (held out, early-stopped) and imagination ran
        assert model.last_refit.steps >= 1 and model.world_model_trainer.total_steps >= 1
        assert model.last_imagination["imagined_transitions"] > 0


# The Dreamer's tiny budget: a refit of 2 steps at step 32, then behaviour updates through 2-step imaginations.
DREAMER_TINY = {
    "learning_starts": 32, "model_learning_starts": 32, "model_train_freq": 32, "model_gradient_steps": 2,
    "model_batch_size": 4, "model_window": 2, "imagination_horizon": 2, "batch_size": 8,
}  # fmt: skip


def test_dreamer_entries_are_constructor_arguments_at_the_reference_ratios():
    config = load_config("achgn_dreamer")
    assert set(config) == {"default", *ENVS}
    for env_id, hyperparams in config.items():
        assert set(hyperparams) - ZOO_KEYS <= ACHGNDreamer.keywords(), env_id
        assert isinstance(hyperparams["n_timesteps"], float | int), env_id
        # 10 world-model updates and 1 behaviour update per environment step, as the reference learner
        assert hyperparams["model_gradient_steps"] / hyperparams["model_train_freq"] == 10, env_id
        assert hyperparams["gradient_steps"] / hyperparams["train_freq"] == 1, env_id
    # the file's default entry is the constructor's defaults, written out
    built = ACHGNDreamer("MlpPolicy", "pendulum")
    for key, value in config["default"].items():
        if key not in ZOO_KEYS | {"world_model"}:
            attribute = getattr(built, key)
            assert getattr(attribute, "frequency", attribute) == value, key
    assert config["default"]["world_model"] is None  # the constructor's default: chosen per task
    assert built.world_model_name == "achgn_coords"


@pytest.mark.parametrize("env_id", ENVS)
def test_every_dreamer_entry_builds_through_rl_zoo3_and_trains(env_id, tmp_path):
    train.register()
    manager = ExperimentManager(
        argparse.Namespace(), "achgn_dreamer", env_id, str(tmp_path), n_timesteps=40, eval_freq=-1,
        hyperparams={**DREAMER_TINY, "policy_kwargs": "dict(net_arch=[32, 32])"}, seed=0, log_interval=-1, verbose=0,
        device="cpu", config=str(train.config_file("achgn_dreamer")),
    )  # fmt: skip
    model, _ = manager.setup_experiment()
    assert type(model) is ACHGNDreamer and model.imagination_horizon == 2
    assert model.return_lambda == entry("achgn_dreamer", env_id)["return_lambda"]
    manager.learn(model)
    assert model.num_timesteps == 40 and model.last_refit is not None and model._n_updates > 0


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
    # an env our file does not list keeps rl_zoo3's own entry where rl_zoo3 has a file for the algorithm
    assert train.zoo_argv(["--algo", "tqc", "--env", "HalfCheetah-v4"]) == ["--algo", "tqc", "--env", "HalfCheetah-v4"]
    assert train.zoo_argv(["--algo", "tqc", "--env", "pendulum"])[:2] == ["--conf-file", str(train.config_file("tqc"))]
    dyna = train.zoo_argv(["--algo", "achgn_dyna_tqc", "--env", "HalfCheetah-v4"])  # rl_zoo3 has none: our default
    assert dyna[:2] == ["--conf-file", str(train.config_file("achgn_dyna_tqc"))]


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

    assert exp_manager.HYPERPARAMS_SAMPLER["achgn_dyna_tqc"] is train.sample_achgn_dyna_tqc_params
    raw_tqc = {**raw, "n_quantiles": 7, "top_quantiles_to_drop_per_net": 2}
    sampled = train.sample_achgn_dyna_tqc_params(
        optuna.trial.FixedTrial(raw_tqc), 1, 1, {"using_her_replay_buffer": False}
    )
    assert HYPERPARAMS_CONVERTER["achgn_dyna_tqc"](raw_tqc) == sampled
    model = ACHGNDynaTQC("MlpPolicy", "pendulum", world_model="dnn", **sampled)
    assert model.real_ratio == 0.3 and model.policy.critic.quantiles_total == 2 * 7
    assert model.top_quantiles_to_drop_per_net == 2
    assert "achgn_dyna_crossq" not in exp_manager.HYPERPARAMS_SAMPLER  # rl_zoo3 has no CrossQ sampler to extend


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
