"""ACHGNDyna on tiny budgets: it learns with every world model, saves and loads, mixes batches, fails clearly."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env

from sb3_achgn.dyna import ACHGNDyna, MixedSampler, WorldModelMismatchError
from sb3_achgn.envs import get_physics_spec
from sb3_achgn.envs.task_functions import task_functions
from sb3_achgn.world_models import UnsupportedSpaceError, WorldModelUnavailableError
from sb3_achgn.world_models.registry import COORDINATE_KEYWORDS

TINY_NETS = {"hidden_sizes": (32, 32), "hamiltonian_sizes": (32, 32), "latent_dim": 4}
FAST = dict(
    learning_starts=50, batch_size=64, gradient_steps=1, model_learning_starts=100, model_train_freq=100,
    model_gradient_steps=30, model_eval_every=10, model_batch_size=16, model_window=4, branches_per_step=1,
    rollout_freq=50, rollout_horizon=2, imagined_buffer_steps=200, ensemble_size=1, n_elites=1, seed=0,
    policy_kwargs={"net_arch": [32, 32]},
)  # fmt: skip


def agent(env="pendulum", world_model="achgn", **kwargs) -> ACHGNDyna:
    world_model_kwargs = {} if world_model in ("dnn", "dnn_residual", "lnn") else TINY_NETS
    settings = {**FAST, **kwargs}
    return ACHGNDyna("MlpPolicy", env, world_model=world_model, world_model_kwargs=world_model_kwargs, **settings)


def parameters(module: th.nn.Module) -> list[th.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


@pytest.mark.parametrize(
    ("env", "reward_source", "termination_source"),
    [
        ("pendulum", "env", "never"),
        ("Pendulum-v1", "closed_form", "closed_form"),
        ("InvertedPendulum-v5", "closed_form", "closed_form"),
        ("Swimmer-v5", "learned", "never"),
        ("Hopper-v5", "learned", "closed_form"),
    ],
)
def test_learns_on_our_systems_and_gymnasium_tasks(env, reward_source, termination_source):
    model = agent(env)
    before = parameters(model.world_model)
    model.learn(300)
    assert model.reward_source == reward_source and model.termination_source == termination_source
    assert model.imagined_buffer.size() > 0
    assert any(not th.equal(a, b) for a, b in zip(before, model.world_model.parameters(), strict=True))
    refit = model.last_refit
    assert refit.best_val_mae <= refit.initial_val_mae and refit.n_holdout >= 2  # held-out, early-stopped refits
    # One imagined step per branch: every branch is either kept or counted as dropped, and what is kept is finite.
    rollout = model.imagine(64, horizon=1)
    assert len(rollout) + rollout.dropped + rollout.uncertain == rollout.n_branches == 64
    assert th.isfinite(rollout.next_observations).all() and th.isfinite(rollout.rewards).all()


@pytest.mark.parametrize("world_model", ["achgn", "achgn_star", "hgn", "inp_hgn", "dnn", "lnn", "achgn_all"])
def test_every_world_model_trains_inside_dyna(world_model):
    model = agent("pendulum", world_model)
    before = parameters(model.world_model)
    model.learn(200)
    assert model.world_model.name == world_model
    assert any(not th.equal(a, b) for a, b in zip(before, model.world_model.parameters(), strict=True))


def test_two_envs():
    env = make_vec_env("sb3_achgn/Pendulum-v0", n_envs=2, seed=0)
    model = agent(env)
    model.learn(400)
    assert model.replay_buffer.n_envs == 2 and model.imagined_buffer.size() > 0


def test_imagined_rewards_are_the_systems_reward():
    model = agent("cartpole")
    model.learn(300)
    buffer = model.imagined_buffer
    n = buffer.size()
    spec = get_physics_spec("cartpole")
    obs, next_obs = buffer.observations[:n, 0], buffer.next_observations[:n, 0]
    expected = spec.reward(obs, buffer.actions[:n, 0], next_obs)
    np.testing.assert_allclose(buffer.rewards[:n, 0], expected, rtol=1e-5, atol=1e-6)


def test_imagination_decodes_changes_since_the_branch():
    """With delta decoding an imagined next observation is x + d(step(s, a)) - d(s), s the encoded x itself."""
    model = agent("pendulum", rollout_horizon=3)
    model.learn(200)
    assert model.world_model.decoding == "delta"
    rollout = model.imagine(32)
    assert len(rollout) > 32  # later steps branch on from imagined observations
    with th.no_grad():
        latent = model.world_model.encode(rollout.observations[:, None])
        after = model.world_model.decode(model.world_model.step(latent, rollout.actions))
        change = after - model.world_model.decode(latent)
    th.testing.assert_close(rollout.next_observations, rollout.observations + change, rtol=1e-5, atol=1e-5)


def test_a_given_reward_function_is_used():
    def reward_fn(obs, action, next_obs):
        return next_obs[:, 0] * 0 + 7.0

    model = agent("Pendulum-v1", reward_fn=reward_fn)
    model.learn(300)
    assert model.reward_source == "reward_fn"
    np.testing.assert_array_equal(model.imagined_buffer.rewards[: model.imagined_buffer.size()], 7.0)


def test_learned_reward_head_fits_the_buffer():
    model = agent("Swimmer-v5", model_gradient_steps=1)
    model.learn(150)
    assert model.reward_source == "learned"
    batch = model.replay_buffer.sample(512)
    obs, act, nxt = batch.observations.float(), batch.actions.float(), batch.next_observations.float()

    def error() -> float:
        with th.no_grad():
            return float(((model.reward_head(obs, act, nxt) - batch.rewards.flatten()) ** 2).mean())

    start = error()
    for _ in range(300):
        model._train_heads(1)
    assert error() < 0.3 * start


def test_save_load_predicts_the_same_and_keeps_learning(tmp_path):
    model = agent("pendulum", model_refit_patience=0)  # the later refits run their 30 steps, the loaded one's too
    model.learn(300)
    model.save(tmp_path / "agent")
    loaded = ACHGNDyna.load(tmp_path / "agent", env=model.get_env())
    obs = np.random.default_rng(0).normal(size=(16, 3))
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    for a, b in zip(model.world_model.state_dict().values(), loaded.world_model.state_dict().values(), strict=True):
        th.testing.assert_close(a, b, rtol=0, atol=0)  # weights, normalization and GECO state
    steps = loaded.world_model_trainer.total_steps
    actor = parameters(loaded.actor)
    loaded.learn(300, reset_num_timesteps=False)
    assert loaded.num_timesteps == 600 and loaded._last_model_train == 600  # refits at 400, 500 and 600
    assert loaded.model_refit_patience == 0  # saved with the agent
    assert loaded.world_model_trainer.total_steps == steps + 3 * 30  # each refit trained
    assert any(not th.equal(a, b) for a, b in zip(actor, loaded.actor.parameters(), strict=True))
    with pytest.raises(WorldModelMismatchError, match="world model 'achgn', not 'dnn'"):
        ACHGNDyna.load(tmp_path / "agent", world_model="dnn")


def test_lnn_on_pendulum_v1_reads_the_task_coordinates_and_loads_without_env(tmp_path):
    """Pendulum-v1 is no sb3_achgn system, but its observation is (cos, sin, speed): the LNN gets the task's
    coordinates (dt 0.05) while imagined rewards stay Pendulum-v1's closed form, and the archive alone rebuilds it."""
    model = agent("Pendulum-v1", world_model="lnn")
    assert model.world_model.physics_spec is task_functions("Pendulum-v1").coordinates
    assert model.world_model.dt == 0.05 and model.reward_source == "closed_form" and model._physics_spec is None
    model.learn(250)
    assert model.last_refit is not None
    model.save(tmp_path / "agent")
    loaded = ACHGNDyna.load(tmp_path / "agent")  # no env
    obs = th.as_tensor(task_functions("Pendulum-v1").whole_range(16, np.random.default_rng(0)))
    actions = th.rand(16, 3, 1, generator=th.Generator().manual_seed(0)) * 2 - 1
    assert loaded.world_model.physics_spec.name == "Pendulum-v1"
    predicted = loaded.world_model.rollout(obs, actions)
    th.testing.assert_close(predicted, model.world_model.rollout(obs, actions), rtol=0, atol=0)
    with pytest.raises(WorldModelUnavailableError, match="Pendulum-v1"):
        agent("Swimmer-v5", world_model="lnn")  # no coordinates for this task


def test_same_seed_same_actions():
    actions = []
    for _ in range(2):
        model = agent("acrobot")
        model.learn(250)
        actions.append(model.predict(np.ones((4, 6)), deterministic=True)[0])
    np.testing.assert_array_equal(actions[0], actions[1])


def test_mixed_batches_follow_real_ratio():
    space = gym.spaces.Box(-1, 1, (2,))
    real, imagined = ReplayBuffer(100, space, space), ReplayBuffer(100, space, space)
    for buffer, value in ((real, 1.0), (imagined, -1.0)):
        for _ in range(50):
            buffer.add(np.full((1, 2), value), np.full((1, 2), value), np.zeros((1, 2)), np.zeros(1), np.zeros(1), [{}])
    batch = MixedSampler(real, imagined, real_ratio=0.25).sample(64)
    assert batch.observations.shape == (64, 2)
    assert int((batch.observations[:, 0] > 0).sum()) == 16
    assert MixedSampler(real, ReplayBuffer(10, space, space), 0.25).sample(8).observations.min() > 0  # none yet


def test_unsupported_spaces_are_refused():
    with pytest.raises(UnsupportedSpaceError, match="Discrete action spaces are not supported"):
        ACHGNDyna("MlpPolicy", "CartPole-v1")

    class ImageEnv(gym.Env):
        observation_space = gym.spaces.Box(0, 255, (16, 16, 3), np.uint8)
        action_space = gym.spaces.Box(-1, 1, (1,))

    with pytest.raises(UnsupportedSpaceError, match="look like images"):
        ACHGNDyna("MlpPolicy", ImageEnv())

    class DictEnv(gym.Env):
        observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (2,))})
        action_space = gym.spaces.Box(-1, 1, (1,))

    with pytest.raises(UnsupportedSpaceError, match="FlattenObservation"):
        ACHGNDyna("MlpPolicy", DictEnv())


def test_a_diverging_world_model_is_survived(monkeypatch):
    model = agent("pendulum")
    monkeypatch.setattr(model.world_model, "loss", lambda o, a: (th.tensor(float("nan"), requires_grad=True), {}))
    model.world_model_trainer.config.max_consecutive_failures = 3
    before = parameters(model.world_model)
    message = "a world-model refit diverged at step 100.*trains without imagination"
    with pytest.warns(UserWarning, match=message) as seen:
        model.learn(400)
    assert sum("refit diverged" in str(w.message) for w in seen) == 1  # four refits diverged; warned once
    assert model.num_timesteps == 400  # SAC kept learning
    # refits at 100, 200, 300 and 400 steps, each given up after 3 non-finite steps; not one attempt per step
    assert model.world_model_failures == 4 and model.world_model_trainer.nonfinite_steps == 12
    for a, b in zip(before, model.world_model.parameters(), strict=True):
        th.testing.assert_close(a, b.detach(), rtol=0, atol=0)  # the last good (here: initial) model is kept


def test_quickstart_trains_evaluates_plots_and_saves(tmp_path, capsys):
    from matplotlib.image import imread
    from stable_baselines3.common.env_util import make_vec_env as make
    from stable_baselines3.common.evaluation import evaluate_policy

    from sb3_achgn.dyna.quickstart import main, training_episodes

    argv = ["--timesteps", "300", "--eval-freq", "150", "--learning-starts", "100", "--eval-episodes", "2"]
    argv += ["--max-episode-steps", "100", "--world-model", "achgn"]
    result = main([*argv, "--env", "acrobot", "--output", str(tmp_path), "--no-progress"])
    evaluations = np.load(tmp_path / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [150, 300]
    assert imread(tmp_path / "learning_curve.png").std() > 0.01
    lengths, returns = training_episodes(tmp_path)  # 300 steps of 100-step episodes, from SB3's monitor file
    assert list(lengths) == [100, 100, 100] and np.all((returns >= 0) & (returns <= 100))  # rewards in [0, 1]
    loaded = ACHGNDyna.load(tmp_path / "model.zip")
    env = make("sb3_achgn/Acrobot-v0", seed=2, env_kwargs={"max_episode_steps": 100})
    returns, _ = evaluate_policy(loaded, env, n_eval_episodes=2, return_episode_rewards=True)
    assert result["eval_mean"] == pytest.approx(np.mean(returns))  # the printed number is the saved agent's
    out = capsys.readouterr().out
    assert f"{result['random_mean']:.1f}" in out and "threshold 700 reached not within 300 steps" in out


def test_quickstart_stops_at_the_threshold_and_cites_sac(tmp_path, capsys):
    from sb3_achgn.dyna.quickstart import main, reference_sac_steps

    argv = ["--timesteps", "600", "--eval-freq", "150", "--learning-starts", "100", "--eval-episodes", "1"]
    # make run's: no world model named, so the default AC-HGN in coordinates in its agents' form
    result = main([*argv, "--threshold=-1e9", "--output", str(tmp_path), "--no-progress"])  # Pendulum-v1
    assert result["timesteps"] == 150 and result["steps_to_threshold"] == 150  # stopped at the first evaluation
    loaded = ACHGNDyna.load(tmp_path / "model.zip")
    assert (loaded.world_model_name, loaded.world_model_kwargs) == ("achgn_coords", COORDINATE_KEYWORDS)
    out = capsys.readouterr().out
    assert f"ACHGNDyna (achgn_coords, {loaded.branch_starts} branches) on Pendulum-v1" in out
    references = reference_sac_steps("Pendulum-v1")
    assert next(iter(references)).startswith("rl-pendulum-v1-ensemble-of-one: sac, 10 updates per step")
    for algo, steps in reference_sac_steps("Pendulum-v1").items():
        assert f"docs/results/{algo}" in out and len(steps) >= 3


@pytest.mark.parametrize("env", ["InvertedDoublePendulum-v5", "Reacher-v5"])
def test_logs_to_csv_and_tensorboard_with_a_progress_bar(env, tmp_path, capsys):
    from stable_baselines3.common.logger import configure

    model = agent(env)
    model.set_logger(configure(str(tmp_path), ["csv", "tensorboard"]))
    model.learn(300, progress_bar=True)
    with (tmp_path / "progress.csv").open() as file:
        header = file.readline().strip().split(",")
    assert {"world_model/holdout_mae", "dyna/imagined_transitions", "dyna/horizon", "train/actor_loss"} <= set(header)
    assert list(tmp_path.glob("events.out.tfevents.*"))
    assert model.reward_source == "closed_form"  # sb3_achgn.envs.task_functions ships theirs
    assert "300/300" in capsys.readouterr().out  # SB3's rich progress bar reached the end
