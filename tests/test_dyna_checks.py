"""Nothing wasted silently: windows that cannot be cut, the trainer's state across save and load, non-finite imagined
rewards, bad keywords (at construction and in ``load``), damaged archives, and the agents' own fixes in errors."""

import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger, configure
from test_dyna import FAST, TINY_NETS, agent

from sb3_achgn.dreamer import ACHGNDreamer
from sb3_achgn.dyna import (
    ACHGNDyna,
    DamagedArchiveError,
    ModelEnv,
    NoRefitError,
    WorldModelMismatchError,
    sample_refit_windows,
)
from sb3_achgn.dyna.windows import NoWindowsError, longest_episode, longest_refit_window
from sb3_achgn.world_models import UnsupportedSpaceError, WorldModelUnavailableError, make_world_model

pytestmark = pytest.mark.usefixtures("one_thread")

DREAMER = {
    "learning_starts": 60, "model_train_freq": 30, "model_gradient_steps": 5, "model_eval_every": 5,
    "imagination_horizon": 3, "batch_size": 16, "policy_kwargs": {"net_arch": [32, 32]}, "seed": 0,
}  # fmt: skip
"""tests/test_dreamer.py's tiny Dreamer."""


def state(module: th.nn.Module) -> dict[str, th.Tensor]:
    return {key: value.detach().clone() for key, value in module.state_dict().items()}


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        th.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


# -- 1. windows that cannot be cut ---------------------------------------------------------------------------------
def test_a_window_no_episode_or_buffer_can_hold_is_refused_at_construction():
    with pytest.raises(ValueError, match=r"model_window=250 is longer than the env's episodes \(max_episode_steps=200"):
        ACHGNDyna("MlpPolicy", "Pendulum-v1", model_window=250)
    with pytest.raises(ValueError, match=r"model_window=16 is longer .*max_episode_steps=10\)"):
        ACHGNDreamer("MlpPolicy", gym.make("InvertedPendulum-v5", max_episode_steps=10), model_window=16)
    with pytest.raises(ValueError, match=r"buffer_size=40 .*fit 3 steps at most; pass model_window <= 3"):
        agent("pendulum", buffer_size=40, model_window=4)
    assert agent("pendulum", buffer_size=40, model_window=3).model_window == 3  # the bound itself is accepted


@pytest.mark.parametrize(("n_stored", "n_envs", "fraction"), [(40, 1, 0.1), (50, 1, 0.1), (30, 2, 0.2), (64, 1, 0.5)])
def test_the_longest_refit_window_is_the_longest_a_full_buffer_gives(n_stored, n_envs, fraction):
    space = gym.spaces.Box(-1, 1, (1,))
    buffer = ReplayBuffer(n_stored * n_envs, space, space, n_envs=n_envs)
    for _ in range(n_stored + 3):  # full, wrapped around, no episode end
        row = np.zeros((n_envs, 1))
        buffer.add(row, row, row, np.zeros(n_envs), np.zeros(n_envs), [{}] * n_envs)
    longest = longest_refit_window(n_stored, n_envs, fraction)
    assert longest_episode(buffer) == n_stored
    rng = np.random.default_rng(0)
    train, holdout = sample_refit_windows(buffer, longest, 100, fraction, 100, rng)
    assert train.observations.shape[1] == longest + 1 and len(holdout) >= 2
    with pytest.raises(NoWindowsError):
        sample_refit_windows(buffer, longest + 1, 100, fraction, 100, rng)


def test_refits_that_cannot_cut_windows_are_counted_warned_about_once_then_an_error(tmp_path):
    # The env's limit (1000 steps) allows 200-step windows; random InvertedPendulum-v5 episodes of a few steps and
    # 251 steps in all hold none. Refits are tried at every training step, then refused after 10 x model_train_freq.
    model = agent("InvertedPendulum-v5", model_window=200, learning_starts=50, model_learning_starts=50,
                  model_train_freq=20)  # fmt: skip
    model.set_logger(configure(str(tmp_path), ["csv"]))
    with (
        pytest.warns(UserWarning, match="no world-model refit at step 51") as warned,
        pytest.raises(NoRefitError, match=r"no world-model refit for 200 environment steps .*shorter model_window"),
    ):
        model.learn(1000)
    assert sum("no world-model refit" in str(warning.message) for warning in warned) == 1
    assert model.last_refit is None and model.refits_skipped == 201 and model.num_timesteps == 251
    with (tmp_path / "progress.csv").open() as file:
        assert "world_model/refits_skipped" in file.readline().strip().split(",")


# -- 2. the trainer's state across save and load -------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["dyna", "dreamer"])
def test_a_loaded_agent_makes_the_refit_the_saved_one_would(kind, tmp_path):
    if kind == "dyna":
        cls, model = ACHGNDyna, agent("pendulum", ensemble_size=2, n_elites=2)
        model.learn(250)  # refits at 100 and 200
    else:
        cls, model = ACHGNDreamer, ACHGNDreamer("MlpPolicy", "pendulum", world_model="achgn", **DREAMER)
        model.learn(100)  # refits at 60 and 90
    model.save(tmp_path / "agent")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = cls.load(tmp_path / "agent")
    loaded.load_replay_buffer(tmp_path / "buffer")
    loaded.set_logger(Logger(None, []))
    assert loaded.world_model_trainer.state_dict().keys() == model.world_model_trainer.state_dict().keys()
    results = []
    for each in (model, loaded):
        th.manual_seed(0)  # SB3's load reseeds torch's and numpy's generators; the refit's own ones are saved
        np.random.seed(0)  # noqa: NPY002 (SB3's ReplayBuffer.sample draws from numpy's global generator)
        assert each._refit()
        results.append(each.last_refit)
    assert not results[1].normalization_fitted  # the normalization stays the saved one
    assert results[0].history == results[1].history and results[0].steps == results[1].steps
    assert_same(state(model.world_model), state(loaded.world_model))
    assert_same(state(model.reward_head), state(loaded.reward_head))
    assert model._model_rng.integers(2**62) == loaded._model_rng.integers(2**62)
    assert model.world_model_trainer.total_steps == loaded.world_model_trainer.total_steps


@pytest.mark.parametrize("refit_patience", [0, 2, None])
def test_refits_after_the_first_stop_at_model_refit_patience(refit_patience, monkeypatch):
    model = agent(
        "pendulum", world_model="dnn", model_patience=1, model_refit_patience=refit_patience,
        model_gradient_steps=60, model_eval_every=10,
    )  # fmt: skip
    trainer, refit, seen = model.world_model_trainer, model.world_model_trainer.refit, []

    def spy(*args, **kwargs):
        result = refit(*args, **kwargs)
        seen.append((kwargs["patience"], result))
        return result

    monkeypatch.setattr(trainer, "refit", spy)
    model.learn(350)  # refits at 100, 200 and 300
    assert [patience for patience, _ in seen] == [None, refit_patience, refit_patience]
    for index, (_, result) in enumerate(seen):
        patience = 1 if index == 0 or refit_patience is None else refit_patience  # None: model_patience's 1
        if patience == 0:  # never early: every step of the cap
            assert result.steps == 60 and not result.stopped_early
        elif result.stopped_early:  # the patience-th held-out check without gain after the best ended it
            assert result.steps == result.best_step + patience * 10
        else:
            assert result.steps == 60 and result.steps - result.best_step < patience * 10


def test_archives_from_before_model_refit_patience_refit_as_they_did(tmp_path):
    model = agent("pendulum", world_model="dnn", model_refit_patience=2)
    model.learn(150)  # one refit: the next would take model_refit_patience
    model.save(tmp_path / "agent.zip")
    with zipfile.ZipFile(tmp_path / "agent.zip") as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(members["data"])
    del data["model_refit_patience"]  # as the archives saved before the keyword existed
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(tmp_path / "before.zip", "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)
    assert ACHGNDyna.load(tmp_path / "agent.zip")._refit_patience() == 2
    assert ACHGNDyna.load(tmp_path / "before.zip")._refit_patience() is None  # model_patience, as before
    assert ACHGNDyna.load(tmp_path / "before.zip", model_refit_patience=3)._refit_patience() == 3


# -- 3. non-finite imagined rewards and terminations ---------------------------------------------------------------
def test_model_env_drops_and_counts_non_finite_rewards_and_terminations():
    model = make_world_model("dnn", system="pendulum")
    obs = th.as_tensor(np.random.default_rng(0).normal(size=(64, 3)))

    def reward(o, a, n):  # NaN where the first coordinate is positive: about half the rows
        return th.where(o[:, 0] > 0, th.tensor(float("nan")), th.tensor(1.0))

    def done(o, a, n):
        return th.where(o[:, 1] > 1.0, th.tensor(float("inf")), th.tensor(0.0))

    rollout = ModelEnv(model, reward, done, clip_sigma=1e9).rollout(obs, lambda o: th.zeros(len(o), 1), horizon=1)
    bad = int(((obs[:, 0] > 0) | (obs[:, 1] > 1.0)).sum())
    assert 0 < bad < 64 and rollout.nonfinite_rewards == bad
    assert len(rollout) == 64 - bad and rollout.dropped == bad  # counted among the dropped
    assert th.isfinite(rollout.rewards).all() and th.isfinite(rollout.dones).all()
    th.testing.assert_close(rollout.observations, obs[~((obs[:, 0] > 0) | (obs[:, 1] > 1.0))].to(rollout.observations))


def test_a_reward_function_returning_nan_does_not_reach_the_agent():
    def reward_fn(obs, action, next_obs):
        return th.where(next_obs[:, 2] > 0, th.tensor(float("nan")), -(next_obs[:, 2] ** 2))

    model = agent("Pendulum-v1", reward_fn=reward_fn)
    with pytest.warns(UserWarning, match=r"not finite on \d+ transitions; they are dropped"):
        model.learn(300)
    n = model.imagined_buffer.size()
    assert n > 0 and np.isfinite(model.imagined_buffer.rewards[:n]).all()
    assert model.nonfinite_rewards > 0 and model.last_imagination["dropped_fraction"] > 0
    assert all(th.isfinite(parameter).all() for parameter in model.policy.parameters())


# -- 4. keywords -----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kind", "keyword", "value", "message"),
    [
        ("dyna", "batch_size", 0, "batch_size must be an integer of at least 1, got 0"),
        ("dyna", "batch_size", -5, "batch_size must be an integer of at least 1, got -5"),
        ("dyna", "gradient_steps", 0, "gradient_steps must be an integer of at least 1 .*got 0"),
        ("dyna", "train_freq", 0, "train_freq must be an integer of at least 1"),
        ("dyna", "learning_rate", float("nan"), "learning_rate must be a finite number of at least 0"),
        ("dyna", "tau", 0.0, r"tau must be in \(0, 1\]"),
        ("dyna", "target_update_interval", 0, "target_update_interval must be an integer of at least 1"),
        ("dyna", "ent_coef", -0.1, "ent_coef must be 'auto'"),
        ("dyna", "model_learning_rate", -1e-3, "model_learning_rate must be a finite number above 0"),
        ("dyna", "n_elites", True, "n_elites must be an integer"),
        ("dyna", "model_refit_patience", -1, "model_refit_patience must be an integer of at least 0, got -1"),
        ("dreamer", "gradient_steps", 0, "gradient_steps must be an integer of at least 1"),
        ("dreamer", "max_grad_norm", float("inf"), "max_grad_norm must be a finite number above 0, got inf"),
        ("dreamer", "entropy_coef", float("inf"), "entropy_coef must be a finite number"),
        ("dreamer", "model_min_window", 0, "model_min_window must be an integer of at least 1"),
    ],
)
def test_bad_keywords_are_refused_at_construction_naming_them(kind, keyword, value, message):
    with pytest.raises(ValueError, match=message):
        if kind == "dyna":
            agent("pendulum", **{keyword: value})
        else:
            ACHGNDreamer("MlpPolicy", "pendulum", world_model="dnn", **{**DREAMER, keyword: value})


def test_load_overrides_pass_the_constructors_checks(tmp_path):
    agent("pendulum", ensemble_size=2, n_elites=2).save(tmp_path / "agent")
    with pytest.raises(ValueError, match=r"real_ratio must be in \[0, 1\], got 5.0"):
        ACHGNDyna.load(tmp_path / "agent", real_ratio=5.0)
    with pytest.raises(ValueError, match="model_batch_size must be an integer of at least 1, got 0"):
        ACHGNDyna.load(tmp_path / "agent", model_batch_size=0)
    with pytest.raises(WorldModelMismatchError, match=r"built with ensemble_size=2, not 3: .*without ensemble_size="):
        ACHGNDyna.load(tmp_path / "agent", ensemble_size=3)
    with pytest.raises(WorldModelMismatchError, match=r"world_model_kwargs=\{'hidden_sizes': \[32, 32\]"):
        ACHGNDyna.load(tmp_path / "agent", world_model_kwargs={**TINY_NETS, "latent_dim": 8})
    loaded = ACHGNDyna.load(tmp_path / "agent", real_ratio=0.25, n_elites=2)  # valid overrides are taken
    assert loaded.real_ratio == 0.25 and loaded.ensemble_size == 2


# -- 5. damaged archives -------------------------------------------------------------------------------------------
def test_damaged_archives_are_reported_as_damaged_naming_the_file_and_member(tmp_path):
    path = tmp_path / "agent.zip"
    agent("pendulum", world_model="dnn").save(path)
    raw = path.read_bytes()
    for share in (0.1, 0.3, 0.5, 0.9):
        cut = tmp_path / f"cut{share}.zip"
        cut.write_bytes(raw[: int(share * len(raw))])
        with pytest.raises(DamagedArchiveError, match=rf"{cut}.* damaged"):
            ACHGNDyna.load(cut)
    rewritten = tmp_path / "member.zip"  # a member replaced by other bytes (its CRC matches them)
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(rewritten, "w") as target:
        for name in source.namelist():
            target.writestr(name, b"\xff\xfe not torch" if name == "achgn_dyna_world_model.pt" else source.read(name))
    with pytest.raises(DamagedArchiveError, match=rf"{rewritten} is damaged: its member 'achgn_dyna_world_model.pt'"):
        ACHGNDyna.load(rewritten)
    with zipfile.ZipFile(path) as archive:  # bytes flipped inside a member, in place: a CRC mismatch
        info = archive.getinfo("policy.pth")
    flipped = bytearray(raw)
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + info.compress_size // 2
    flipped[start : start + 8] = bytes(255 - b for b in flipped[start : start + 8])
    (tmp_path / "flipped.zip").write_bytes(bytes(flipped))
    with pytest.raises(DamagedArchiveError, match=r"its member 'policy\.pth' is corrupted"):
        ACHGNDyna.load(tmp_path / "flipped.zip")
    SAC("MlpPolicy", "Pendulum-v1").save(tmp_path / "sac")  # a sound archive of another algorithm: that diagnosis
    with pytest.raises(WorldModelMismatchError, match="not an archive of a model-based agent"):
        ACHGNDyna.load(tmp_path / "sac")


# -- 7. the agents' own fixes in errors ----------------------------------------------------------------------------
def test_errors_name_the_agents_own_fix():
    with pytest.raises(WorldModelUnavailableError, match=r"ACHGNDyna\(world_model='lnn'\) needs") as error:
        ACHGNDyna("MlpPolicy", "Swimmer-v5", world_model="lnn", **{**FAST, "ensemble_size": 1})
    assert "env='pendulum'" in str(error.value) and "system=" not in str(error.value)

    class CellEnv(gym.Env):  # FrozenLake-like cells, with a continuous action
        observation_space = gym.spaces.Discrete(16)
        action_space = gym.spaces.Box(-1, 1, (1,))

    with pytest.raises(UnsupportedSpaceError, match="Discrete observation is a label") as error:
        ACHGNDyna("MlpPolicy", CellEnv())
    assert "Flatten" not in str(error.value)
