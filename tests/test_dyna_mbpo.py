"""ACHGNDyna's MBPO machinery and the defects it once had: divergence, loading alone, n-step, VecNormalize, keywords."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize
from test_dyna import TINY_NETS, agent

from sb3_achgn.dyna import ACHGNDyna, MixedSampler, ModelEnv, WorldModelMismatchError, horizon_at
from sb3_achgn.dyna import windows as windows_module
from sb3_achgn.world_models import WorldModelEnsemble, make_world_model


def state(module: th.nn.Module) -> dict[str, th.Tensor]:
    return {name: value.detach().clone() for name, value in module.state_dict().items()}


def assert_same_state(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        th.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)


# -- divergence ------------------------------------------------------------------------------------------------
def test_a_refit_that_diverges_after_a_good_one_keeps_the_good_model(monkeypatch):
    model = agent("pendulum")
    initial = state(model.world_model)
    model.learn(300)
    good = state(model.world_model)
    assert any(not th.equal(initial[name], good[name]) for name in good)  # the good refits moved it
    model.world_model_trainer.config.max_consecutive_failures = 3
    monkeypatch.setattr(model.world_model, "loss", lambda o, a: (th.tensor(float("nan"), requires_grad=True), {}))
    model.last_imagination = {}
    message = r"diverged at step 400 and kept the state it started from; world_model/"
    with pytest.warns(UserWarning, match=message) as seen:
        model.learn(200, reset_num_timesteps=False)
    assert not any("without imagination" in str(w.message) for w in seen)  # the good model imagines on
    assert model.world_model_failures == 2  # the refits at 400 and 500 steps
    assert model.world_model_trainer.nonfinite_steps == 6  # 3 per refit: the failure count restarts after each
    assert_same_state(state(model.world_model), good)  # not the initial weights: the last good refit's
    assert model.last_imagination["imagined_transitions"] > 0  # imagination goes on from the good model


def test_the_issue_reproduction_keeps_a_finite_model():
    model = ACHGNDyna(
        "MlpPolicy", "pendulum", model_learning_rate=1e3, learning_starts=20, model_learning_starts=50,
        model_train_freq=50, model_gradient_steps=10, branches_per_step=1, batch_size=32, model_window=4,
        ensemble_size=1, n_elites=1, gradient_steps=1, seed=0, world_model="achgn", world_model_kwargs=TINY_NETS,
    )  # fmt: skip
    model.learn(300)
    assert all(th.isfinite(value).all() for value in model.world_model.state_dict().values())
    rollout = model.imagine(16)
    assert th.isfinite(rollout.next_observations).all()


# -- save and load ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("env", "world_model", "reward_source"),
    [("pendulum", "achgn", "env"), ("pendulum", "lnn", "env"), ("Pendulum-v1", "dnn_residual", "closed_form")],
)
def test_load_without_env_rebuilds_the_world_model_and_its_rewards(tmp_path, env, world_model, reward_source):
    model = agent(env, world_model, ensemble_size=2, n_elites=2)
    model.learn(250)
    model.save(tmp_path / "agent")
    loaded = ACHGNDyna.load(tmp_path / "agent")  # the README's snippet: no env
    assert loaded.world_model.dt == model.world_model.dt != 1.0
    assert isinstance(loaded.world_model, WorldModelEnsemble) and loaded.world_model.ensemble_size == 2
    assert loaded.reward_source == model.reward_source == reward_source
    assert_same_state(state(loaded.world_model), state(model.world_model))
    obs = th.as_tensor(model.replay_buffer.observations[:64, 0])
    actions = th.as_tensor(model.replay_buffer.actions[:64, 0])
    predictions = []
    for agent_ in (model, loaded):
        agent_._elite_generator.manual_seed(0)  # the same elites drawn
        predictions.append(agent_.model_env.predict(obs, actions))
    for a, b in zip(*predictions, strict=True):
        th.testing.assert_close(a, b, rtol=0, atol=0)
    next_obs = model.model_env.predict(obs, actions)[0]
    th.testing.assert_close(
        loaded._imagined_reward(obs, actions, next_obs), model._imagined_reward(obs, actions, next_obs)
    )
    loaded.set_env(make_vec_env(model.get_env().envs[0].spec.id, n_envs=1, seed=1))
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded.world_model.dt == model.world_model.dt and loaded.reward_source == reward_source


def test_cross_loading_is_refused_clearly(tmp_path):
    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}).save(tmp_path / "sac")
    with pytest.raises(WorldModelMismatchError, match=r"not an archive of a model-based agent.*SAC\.load"):
        ACHGNDyna.load(tmp_path / "sac")
    model = agent("Pendulum-v1")
    model.learn(120)
    model.save(tmp_path / "dyna")
    sac = SAC.load(tmp_path / "dyna")  # the reverse: SAC reads the actor and critics and ignores the world model
    obs = model.replay_buffer.observations[:8, 0]
    np.testing.assert_array_equal(sac.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_an_archive_saved_to_a_file_object_loads(tmp_path):
    import io

    model = agent("pendulum")
    model.learn(150)
    buffer = io.BytesIO()
    model.save(buffer)
    loaded = ACHGNDyna.load(buffer)
    assert_same_state(state(loaded.world_model), state(model.world_model))


# -- n-step returns and VecNormalize ---------------------------------------------------------------------------
def test_mixed_batches_keep_n_step_discounts():
    space = gym.spaces.Box(-1, 1, (2,))
    real = NStepReplayBuffer(100, space, space, n_steps=3, gamma=0.9)
    imagined = ReplayBuffer(100, space, space)
    for buffer, value in ((real, 1.0), (imagined, -1.0)):
        for _ in range(50):
            buffer.add(np.full((1, 2), value), np.full((1, 2), value), np.zeros((1, 2)), np.zeros(1), np.zeros(1), [{}])
    batch = MixedSampler(real, imagined, real_ratio=0.5, gamma=0.9).sample(64)
    real_rows = batch.observations[:, 0] > 0
    assert int(real_rows.sum()) == 32
    # gamma**3 for full n-step returns (the newest transitions have fewer steps behind the write head)
    assert float((batch.discounts[real_rows] - 0.9**3).abs().lt(1e-6).float().mean()) > 0.8
    th.testing.assert_close(batch.discounts[~real_rows], th.full_like(batch.discounts[~real_rows], 0.9))


def test_n_step_agent_trains_with_its_discounts(monkeypatch):
    model = agent("pendulum", n_steps=3)
    seen = []
    sample = MixedSampler.sample
    monkeypatch.setattr(MixedSampler, "sample", lambda self, *a, **k: seen.append(sample(self, *a, **k)) or seen[-1])
    model.learn(250)
    assert seen and all(batch.discounts is not None for batch in seen)
    assert any(bool((batch.discounts < model.gamma - 1e-6).any()) for batch in seen)  # gamma**3 on real rows


def test_under_vecnormalize_the_actor_sees_normalized_observations():
    env = VecNormalize(make_vec_env("sb3_achgn/Pendulum-v0", n_envs=1, seed=0))
    model = agent(env)
    model.learn(250)
    raw = th.as_tensor(model.replay_buffer.observations[:32, 0])
    normalized = th.as_tensor(env.normalize_obs(raw.numpy()))
    th.manual_seed(0)
    imagined = model._imagination_policy(raw)
    th.manual_seed(0)
    expected, _ = model.actor.action_log_prob(normalized)
    th.testing.assert_close(imagined, expected)
    th.manual_seed(0)
    assert not th.allclose(imagined, model.actor.action_log_prob(raw)[0])
    stored = model.imagined_buffer.observations[: model.imagined_buffer.size(), 0]
    assert np.abs(stored[:, :2]).max() <= 1.0 + 1e-3  # raw cos and sin: the world model's units


# -- keywords ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("keyword", "value", "message"),
    [
        ("rollout_horizon", 0, "rollout_horizon must be at least 1"),
        ("rollout_horizon", -3, "rollout_horizon must be at least 1"),
        ("rollout_horizon", [10, 5, 1, 4], "0 <= start <= end"),
        ("model_gradient_steps", -1, "model_gradient_steps must be an integer of at least 1"),
        ("model_batch_size", 0, "model_batch_size must be an integer of at least 1"),
        ("model_window", 0, "model_window must be an integer of at least 1"),
        ("clip_sigma", -1, "clip_sigma must be a positive number"),
        ("clip_sigma", float("nan"), "clip_sigma must be a positive number"),
        ("branches_per_step", 0, "branches_per_step must be an integer of at least 1"),
        ("n_elites", 9, r"n_elites must be in \[1, ensemble_size=7\]"),
        ("real_ratio", 1.5, r"real_ratio must be in \[0, 1\]"),
        ("max_disagreement", 0.0, "max_disagreement must be positive"),
        ("branch_starts", "everywhere", "branch_starts must be 'replay', 'whole_range'"),
        ("branch_starts_fraction", 0.0, r"branch_starts_fraction must be in \(0, 1\]"),
        ("branch_starts_fraction", 1.5, r"branch_starts_fraction must be in \(0, 1\]"),
    ],
)
def test_bad_keywords_are_refused_with_the_fix(keyword, value, message):
    kwargs = {"ensemble_size": 7, "n_elites": 5, keyword: value}
    with pytest.raises(ValueError, match=message):
        ACHGNDyna("MlpPolicy", "pendulum", **kwargs)


def test_a_horizon_schedule_that_gives_zero_is_refused():
    with pytest.raises(ValueError, match="schedule gave 0"):
        horizon_at(lambda progress: 0, 0, 1.0)


# -- MBPO's model use --------------------------------------------------------------------------------------------
def test_mbpo_horizon_schedule():
    schedule = [100, 300, 1, 5]
    assert [horizon_at(schedule, t, 1.0) for t in (0, 100, 200, 300, 10_000)] == [1, 1, 3, 5, 5]


def test_imagination_volume_scales_with_environment_steps():
    model = agent("pendulum", branches_per_step=3, rollout_freq=50, rollout_horizon=1, imagined_buffer_steps=1000)
    model.learn(300)
    # refreshes at 100 (the first refit), 150, 200, 250, 300 steps, each 3 branches per step since the last
    assert model.imagined_buffer.size() == 5 * 3 * 50
    assert model.imagined_buffer.buffer_size == 3 * 1000


def test_imagined_buffer_keeps_the_newest_steps():
    model = agent("pendulum", branches_per_step=2, rollout_freq=50, rollout_horizon=1, imagined_buffer_steps=100)
    model.learn(300)
    assert model.imagined_buffer.full and model.imagined_buffer.buffer_size == 200


def test_ensemble_imagination_takes_one_elite_prediction_per_transition():
    model = agent("pendulum", world_model="dnn_residual", ensemble_size=4, n_elites=2, rollout_horizon=1)
    model.learn(250)
    ensemble = model.world_model
    rollout = model.imagine(64)
    with th.no_grad():
        obs, actions = rollout.observations, rollout.actions
        latent = ensemble.encode(obs[:, None])
        members = ensemble.decode_members(ensemble.step(latent, actions), ensemble.member_decoding_offset(obs, latent))
    # (E, N, obs_dim) -> distance of each member's prediction to the stored one (E, N)
    distance = (members - rollout.next_observations).abs().amax(-1)
    chosen = distance.argmin(0)
    assert (distance.amin(0) < 1e-5).all()  # every transition is one member's own prediction
    assert set(chosen.tolist()) == set(ensemble.elite_indices.tolist())  # and only elites are drawn, all of them


def test_disagreement_stops_branches():
    model = agent("pendulum", world_model="dnn_residual", ensemble_size=3, n_elites=3, rollout_horizon=4)
    model.learn(250)
    free = model.imagine(64)
    model.max_disagreement = 1e-9
    stopped = model.imagine(64)
    assert len(free) == 64 * 4 and len(stopped) == 0 and stopped.uncertain == 64
    model.max_disagreement = float(np.nanquantile(free.mean_disagreement, 0.5)) * 10
    assert 0 < len(model.imagine(64)) <= 64 * 4


# -- where branches start --------------------------------------------------------------------------------------
def drawn_branch_starts(env: str, fraction: float) -> tuple[np.ndarray, np.ndarray, ACHGNDyna]:
    """The drawn starts of 64 branches after 250 steps, checked to come after the replay ones, with the replay
    observations and the agent."""
    model = agent(env, world_model="dnn_residual", ensemble_size=2, n_elites=2, rollout_horizon=1,
                  branch_starts="whole_range", branch_starts_fraction=fraction, clip_sigma=1e9)  # fmt: skip
    model.learn(250)
    starts = model.imagine(64).observations.numpy()
    replay = model.replay_buffer.observations[: model.replay_buffer.size(), 0]
    distance = np.abs(starts[:, None] - replay[None]).max(-1).min(-1)  # to the nearest row of the (float64) buffer
    n_replay = 64 - round(fraction * 64)
    assert (distance[:n_replay] < 1e-6).all() and (distance[n_replay:] > 1e-3).all()  # rows of the buffer, then drawn
    drawn = starts[n_replay:]
    # states of a pendulum (cos, sin, angular velocity) over the whole circle
    np.testing.assert_allclose(drawn[:, 0] ** 2 + drawn[:, 1] ** 2, 1.0, atol=1e-5)
    return drawn, replay, model


def test_whole_range_branches_start_at_drawn_states_of_the_system_and_at_replay_states():
    drawn, replay, model = drawn_branch_starts("pendulum", 0.25)  # 48 rows of the buffer, then 16 drawn
    assert drawn[:, 0].max() > 0.5 > replay[:, 0].max()  # some within 60 degrees of upright; the buffer has none
    assert np.abs(drawn[:, 2]).max() <= model._physics_spec.typical_velocity[0]


def test_a_branch_starts_function_gets_the_model_generator_and_its_states_are_used():
    calls = []

    def starts(n, rng):
        calls.append((n, isinstance(rng, np.random.Generator)))
        return np.tile(np.array([[1.0, 0.0, 0.5]], dtype=np.float32), (n, 1))  # upright, turning

    model = agent("pendulum", world_model="dnn_residual", ensemble_size=2, n_elites=2, rollout_horizon=1,
                  branch_starts=starts, branch_starts_fraction=0.5, clip_sigma=1e9)  # fmt: skip
    model.learn(250)
    calls.clear()
    observations = model.imagine(10).observations.numpy()
    assert calls == [(5, True)]
    np.testing.assert_array_equal(observations[5:], np.tile([1.0, 0.0, 0.5], (5, 1)))


def test_pendulum_v1_whole_range_branches_start_at_speeds_its_resets_never_give():
    drawn, replay, _ = drawn_branch_starts("Pendulum-v1", 0.5)
    assert np.abs(drawn[:, 2]).max() > np.abs(replay[:, 2]).max() and np.abs(drawn[:, 2]).max() <= 8.0


def test_branch_starts_that_cannot_work_are_refused_with_the_fix():
    with pytest.raises(ValueError, match="Swimmer-v5, which has no whole-range draw: pass a function"):
        agent("Swimmer-v5", world_model="dnn_residual", ensemble_size=1, n_elites=1,
              branch_starts="whole_range")  # fmt: skip
    model = agent("pendulum", world_model="dnn_residual", ensemble_size=1, n_elites=1,
                  branch_starts=lambda n, rng: np.zeros((n, 2)))  # fmt: skip
    wrong_shape = r"must return 25 finite raw observations of shape \(25, 3\); it returned shape \(25, 2\)"
    with pytest.raises(ValueError, match=wrong_shape):
        model.learn(150)  # the first refresh, at the first refit (step 100): 50 branches, 25 of them drawn


@pytest.mark.parametrize(
    ("env", "world_model", "starts", "clip"),
    [
        ("Pendulum-v1", None, "whole_range", math.inf),  # achgn_coords, the default, reads the task's coordinates
        ("pendulum", "lnn", "whole_range", math.inf),
        ("cartpole", "achgn_mech", "whole_range", math.inf),
        ("Pendulum-v1", "achgn", "replay", 10.0),  # learns its phase space
        ("pendulum", "dnn_residual", "replay", 10.0),
        ("Swimmer-v5", None, "replay", 10.0),  # no coordinates, no whole-range draw: the latent AC-HGN
    ],
)
def test_branch_starts_and_clip_sigma_by_default_follow_the_world_model(env, world_model, starts, clip, tmp_path):
    kwargs = {} if world_model is None else {"world_model": world_model}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Swimmer's fallback to the latent AC-HGN, tested elsewhere
        model = ACHGNDyna("MlpPolicy", env, ensemble_size=1, n_elites=1, **kwargs)
    assert (model.branch_starts, model.clip_sigma, model.model_env.clip_sigma) == (starts, clip, clip)
    model.save(tmp_path / "agent")
    loaded = ACHGNDyna.load(tmp_path / "agent")
    assert (loaded.branch_starts, loaded.clip_sigma, loaded.model_env.clip_sigma) == (starts, clip, clip)


def test_branch_starts_and_clip_sigma_given_are_kept_and_the_choice_is_printed(capsys):
    model = ACHGNDyna("MlpPolicy", "Pendulum-v1", ensemble_size=1, n_elites=1, branch_starts="replay", clip_sigma=3.0)
    assert (model.branch_starts, model.clip_sigma) == ("replay", 3.0)
    model = ACHGNDyna("MlpPolicy", "Pendulum-v1", ensemble_size=1, n_elites=1, clip_sigma=3.0, verbose=1)
    assert (model.branch_starts, model.clip_sigma) == ("whole_range", 3.0)
    assert "branch_starts='whole_range'" in capsys.readouterr().out
    model = ACHGNDyna("MlpPolicy", "pendulum", world_model="dnn", ensemble_size=1, n_elites=1,
                      branch_starts="whole_range")  # fmt: skip
    assert model.clip_sigma == math.inf  # drawn starts lie beyond the real data on purpose


def test_clip_sigma_inf_keeps_every_finite_prediction_even_where_the_data_did_not_vary():
    model = make_world_model("dnn", system="pendulum")
    model.obs_std.zero_()  # a coordinate the real data never moved: inf * 0 must not drop every prediction
    predictions = th.tensor([[1e6, -1e6, 3.0], [0.0, float("nan"), 0.0], [float("inf"), 0.0, 0.0]])
    unbounded = ModelEnv(model, lambda o, a, n: th.zeros(len(o)), clip_sigma=math.inf)
    assert unbounded._in_bounds(predictions).tolist() == [True, False, False]  # non-finite ones are still dropped
    bounded = ModelEnv(model, lambda o, a, n: th.zeros(len(o)), clip_sigma=1e9)
    assert bounded._in_bounds(predictions).tolist() == [False, False, False]


def test_refits_hold_out_the_newest_windows_and_cut_starts_once(monkeypatch):
    calls = []
    original = windows_module.valid_window_starts
    monkeypatch.setattr(windows_module, "valid_window_starts", lambda *a: calls.append(1) or original(*a))
    model = agent("pendulum", model_train_freq=1000, model_gradient_steps=20)
    model.learn(150)
    assert len(calls) == 1  # one refit, one pass over the buffer
    train, holdout = windows_module.sample_refit_windows(
        model.replay_buffer, 4, 10_000, 0.1, 1000, np.random.default_rng(0)
    )
    newest = model.replay_buffer.observations[135:150, 0]
    # every held-out window starts in the newest 10 % and no training window reaches it
    assert all(any(np.allclose(w[0], row) for row in newest) for w in holdout.observations)
    assert len(train) + len(holdout) <= 150


def test_termination_is_learned_where_the_env_terminates_without_a_closed_form():
    class Falls(gym.Env):
        """Terminates after 5 steps; no closed form is shipped for it."""

        observation_space = gym.spaces.Box(-10, 10, (2,))
        action_space = gym.spaces.Box(-1, 1, (1,))
        dt = 0.1

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return np.zeros(2, dtype=np.float32), {}

        def step(self, action):
            self.t += 1
            return np.full(2, self.t / 10, dtype=np.float32), 1.0, self.t >= 5, False, {}

    model = agent(Falls(), world_model="dnn")
    assert model.termination_source == "never"
    model.learn(150)
    assert model.termination_source == "learned" and model.reward_source == "learned"


def test_tensorboard_names_the_run_achgndyna(tmp_path):
    model = agent("pendulum", tensorboard_log=str(tmp_path))
    model.learn(60)
    assert [path.name for path in tmp_path.iterdir()] == ["ACHGNDyna_1"]


def test_model_env_rolls_out_any_policy():
    world_model = make_world_model("dnn", system="pendulum")
    model_env = ModelEnv(world_model, reward_fn=lambda o, a, n: -n[:, 0], termination_fn=lambda o, a, n: n[:, 1] > 0)
    obs = th.zeros(8, 3)
    rollout = model_env.rollout(obs, lambda o: th.zeros(len(o), 1), horizon=3)
    assert rollout.n_branches == 8 and len(rollout) >= 8
    th.testing.assert_close(rollout.rewards, -rollout.next_observations[:, 0])
    with pytest.raises(ValueError, match="horizon must be at least 1"):
        model_env.rollout(obs, lambda o: th.zeros(len(o), 1), horizon=0)
