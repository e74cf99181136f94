"""ACHGNDreamer: the λ-return by hand, gradients through the model into the actor only, save/load, non-finite
updates, ensembles (one elite per trajectory), determinism and clear errors."""

import copy
import statistics

import numpy as np
import pytest
import torch as th

from sb3_achgn.benchmarks import speed
from sb3_achgn.benchmarks.dreamer_speed import bench_dreamer_step_cost
from sb3_achgn.dreamer import ACHGNDreamer, imagine, lambda_returns
from sb3_achgn.dreamer.dreamer import BEHAVIOUR_LOGS
from sb3_achgn.dyna import ACHGNDyna, NoRefitError, WorldModelMismatchError
from sb3_achgn.utils.cli import format_assignments
from sb3_achgn.world_models import WORLD_MODELS, WorldModelEnsemble, make_world_model
from sb3_achgn.world_models.spaces import UnsupportedSpaceError

pytestmark = pytest.mark.usefixtures("one_thread")

# A tiny Dreamer: 60 random steps, refits of 5 steps every 30, 3-step imagination from 16 start states.
FAST = {
    "learning_starts": 60, "model_train_freq": 30, "model_gradient_steps": 5, "model_eval_every": 5,
    "imagination_horizon": 3, "batch_size": 16, "policy_kwargs": {"net_arch": [32, 32]}, "seed": 0,
}  # fmt: skip


def make(world_model: str = "dnn", env: str = "pendulum", **kwargs) -> ACHGNDreamer:
    return ACHGNDreamer("MlpPolicy", env, world_model=world_model, **{**FAST, **kwargs})


def state(module: th.nn.Module) -> dict[str, th.Tensor]:
    return {key: value.detach().clone() for key, value in module.state_dict().items()}


def assert_same(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        th.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def test_lambda_return_by_hand():
    # T = 3 steps, B = 2 trajectories; the second terminates at its second transition.
    rewards = th.tensor([[1.0, 2.0], [0.5, -1.0], [2.0, 3.0]])
    next_values = th.tensor([[10.0, 20.0], [11.0, 21.0], [12.0, 22.0]])  # V'(s_1), V'(s_2), V'(s_3)
    continues = th.tensor([[1.0, 1.0], [1.0, 0.0], [1.0, 1.0]])
    gamma, lam = 0.9, 0.8
    expected = np.zeros((3, 2))
    for b in range(2):
        following = next_values[2, b].item()  # V_λ(s_3) = V'(s_3)
        for t in (2, 1, 0):
            r, v, c = rewards[t, b].item(), next_values[t, b].item(), continues[t, b].item()
            following = r + gamma * c * ((1 - lam) * v + lam * following)
            expected[t, b] = following
    # the first trajectory, written out: G_2 = 2 + 0.9 * 12
    assert expected[2, 0] == pytest.approx(2 + 0.9 * 12)
    assert expected[1, 0] == pytest.approx(0.5 + 0.9 * (0.2 * 11 + 0.8 * (2 + 0.9 * 12)))
    assert expected[1, 1] == pytest.approx(-1.0)  # a termination: the reward alone
    got = lambda_returns(rewards, next_values, continues, gamma, lam)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6)


def test_lambda_return_limits():
    generator = th.Generator().manual_seed(0)
    rewards, next_values = th.randn(5, 4, generator=generator), th.randn(5, 4, generator=generator)
    ones = th.ones(5, 4)
    # λ = 0: one-step TD targets r_t + gamma V'(s_{t+1})
    th.testing.assert_close(lambda_returns(rewards, next_values, ones, 0.9, 0.0), rewards + 0.9 * next_values)
    # λ = 1: the discounted sum of rewards, bootstrapped with V'(s_T)
    discounts = 0.9 ** th.arange(5.0)
    first = (discounts[:, None] * rewards).sum(0) + 0.9**5 * next_values[-1]
    th.testing.assert_close(lambda_returns(rewards, next_values, ones, 0.9, 1.0)[0], first)
    with pytest.raises(ValueError, match="one shape"):
        lambda_returns(rewards, next_values[:-1], ones, 0.9, 0.5)


def trained(world_model: str = "dnn", steps: int = 100, **kwargs) -> ACHGNDreamer:
    agent = make(world_model, **kwargs)
    agent.learn(steps)
    assert agent.last_refit is not None and agent._n_updates > 0
    return agent


@pytest.mark.parametrize("world_model", ["achgn", "lnn"])
def test_actor_gradient_is_the_one_through_the_model(world_model):
    """One step, no entropy: the actor loss is -(r(s_1) + gamma V'(s_1)) with s_1 = f(s_0, a_0), so the actor's gradient
    is the model's (and the reward's) chain rule; recomputed by hand through the model's own step, it must agree,
    and the world model, the reward head and the target critic must get no gradient."""
    agent = make(world_model, imagination_horizon=1, entropy_coef=0.0)
    agent.learn(70)  # past the first refit: the model is normalized and trained a little
    start = th.as_tensor(agent.replay_buffer.observations[:16, 0])
    model_before, target_before = state(agent.world_model), state(agent.critic_target)

    # By hand, with the same noise: a_0 ~ pi(s_0); s_1 = decode(step(encode(s_0), a_0)) + offset.
    th.manual_seed(123)
    action, _ = agent.actor.action_log_prob(start.float())
    model = agent.world_model
    latent = model.encode(start.to(model.obs_mean)[:, None])
    offset = model.decoding_offset(start.to(model.obs_mean), latent).detach()
    next_obs = (model.decode(model.step(latent.detach(), action.to(model.obs_mean))) + offset).float()
    reward = agent._imagined_reward(start, action, next_obs)
    loss = -(reward + agent.gamma * agent.critic_target(next_obs)).mean()
    expected = th.autograd.grad(loss, list(agent.actor.parameters()))
    agent.world_model.zero_grad(set_to_none=True)
    agent.critic_target.zero_grad(set_to_none=True)

    agent.actor.optimizer.step = lambda: None  # keep the weights, to compare the gradients
    agent.critic.optimizer.step = lambda: None
    th.manual_seed(123)
    agent.max_grad_norm = 1e9  # no clipping
    assert agent.behaviour_update(start)
    for got, want in zip(agent.actor.parameters(), expected, strict=True):
        th.testing.assert_close(got.grad, want, rtol=1e-4, atol=1e-6)
    assert any(float(grad.abs().sum()) > 0 for grad in expected)  # a real signal through the model
    assert all(parameter.grad is None for parameter in agent.world_model.parameters())
    assert all(parameter.grad is None for parameter in agent.critic_target.parameters())
    assert all(parameter.grad is None for parameter in agent.reward_head.parameters())
    assert all(parameter.requires_grad for parameter in agent.world_model.parameters())  # unfrozen after
    assert_same(state(agent.world_model), model_before)
    assert_same(state(agent.critic_target), target_before)


def test_behaviour_update_logs_what_shows_a_dead_actor():
    """The logged saturation and log sigma are the actor's on the start states: a mean pushed far out saturates every
    action component (``dreamer/action_saturation`` 1), a centred one none."""
    agent = make("dnn", learning_rate=0.0)
    agent.learn(70)
    start = th.as_tensor(agent.replay_buffer.observations[:16, 0])
    with th.no_grad():
        agent.actor.mu.weight.zero_()
        agent.actor.mu.bias.fill_(60.0)
    logs = agent.behaviour_update(start)
    assert logs["action_saturation"] == 1.0
    with th.no_grad():
        agent.actor.mu.bias.zero_()
        agent.actor.log_std.weight.zero_()
        agent.actor.log_std.bias.fill_(-1.0)
    logs = agent.behaviour_update(start)
    assert logs["action_saturation"] == 0.0 and logs["actor_log_std"] == pytest.approx(-1.0)
    with th.no_grad():
        value = agent.critic(start).mean()
    assert logs["value"] == pytest.approx(float(value), rel=1e-5)
    assert set(logs) == set(BEHAVIOUR_LOGS)


def test_save_load_predicts_identically_and_keeps_learning(tmp_path):
    agent = trained("achgn")
    agent.save(tmp_path / "dreamer")
    loaded = ACHGNDreamer.load(tmp_path / "dreamer")  # no env: everything rebuilds from the archive
    obs = agent.replay_buffer.observations[:32, 0]
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], agent.predict(obs, deterministic=True)[0])
    actions, start = th.rand(32, 5, 1) * 2 - 1, th.as_tensor(obs, dtype=th.float32)
    th.testing.assert_close(loaded.world_model.rollout(start, actions), agent.world_model.rollout(start, actions))
    assert_same(state(loaded.critic_target), state(agent.critic_target))
    assert loaded.world_model_name == "achgn" and loaded.reward_source == "env"
    assert loaded._n_updates == agent._n_updates
    assert loaded.actor.optimizer.state_dict()["state"].keys() == agent.actor.optimizer.state_dict()["state"].keys()
    assert set(loaded.get_parameters()) == {"policy", "actor.optimizer", "critic.optimizer"}
    loaded.set_env(agent.get_env())
    updates = loaded._n_updates
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded._n_updates > updates and loaded.last_refit is not None


def test_a_non_finite_row_is_dropped_from_its_update_not_the_update():
    agent = trained()
    start = th.as_tensor(agent.replay_buffer.observations[:16, 0]).clone()
    start[3, 0] = float("nan")
    good = th.arange(16) != 3
    saved = [copy.deepcopy(module.state_dict()) for module in (agent.policy, agent.actor.optimizer,
                                                                agent.critic.optimizer)]  # fmt: skip
    th.manual_seed(5)
    with pytest.warns(UserWarning, match="1 of 16 imagined trajectories were not finite"):
        with_nan = agent.behaviour_update(start)
    after_nan = state(agent.policy)
    assert with_nan and agent.nonfinite_rows == 1 and agent.nonfinite_updates == 0
    for module, saved_state in zip((agent.policy, agent.actor.optimizer, agent.critic.optimizer), saved, strict=True):
        module.load_state_dict(saved_state)
    agent._n_updates -= 1
    th.manual_seed(5)
    assert agent.behaviour_update(start[good]) == with_nan  # the update the 15 finite rows make alone
    assert_same(state(agent.policy), after_nan)
    assert not th.equal(after_nan["actor.mu.weight"], saved[0]["actor.mu.weight"])
    # Every row non-finite: nothing to update with, skipped and counted.
    before = state(agent.policy)
    assert agent.behaviour_update(th.full_like(start, float("nan"))) == {}
    assert agent.nonfinite_updates == 1 and agent.nonfinite_rows == 17
    assert_same(state(agent.policy), before)
    assert all(parameter.grad is None for parameter in agent.actor.parameters())


def test_the_dreamer_learns_where_early_episodes_are_shorter_than_its_window():
    # Random InvertedPendulum-v5 episodes last about 5 steps, and 2 held-out windows of 40 steps need 410 stored
    # ones: no 40-step windows in 300 steps. After model_train_freq steps without one, the refits take the longest
    # windows there are (model_min_window=2 by default).
    agent = make("dnn", env="InvertedPendulum-v5", model_window=40, learning_starts=100, model_train_freq=50)
    with pytest.warns(UserWarning, match=r"no refit windows of model_window=40 steps for 50 steps"):
        agent.learn(300)
    assert agent.last_refit is not None and agent._n_updates > 0
    assert 2 <= agent.refit_window < 40 and agent.refits_skipped == 50  # the first due refit waited, no later one
    with pytest.raises(NoRefitError, match="no world-model refit for 100"):  # no fallback: waits, then an error
        make("dnn", env="InvertedPendulum-v5", model_window=40, learning_starts=100, model_train_freq=10,
             model_min_window=None).learn(300)  # fmt: skip


def test_same_seed_same_run():
    first, second = trained(steps=90), trained(steps=90)
    assert_same(state(first.policy), state(second.policy))
    assert_same(state(first.world_model), state(second.world_model))
    assert trained(steps=90, seed=1).policy.state_dict()["actor.mu.weight"].ne(first.actor.mu.weight).any()


def test_an_ensemble_trajectory_follows_one_elite():
    ensemble = WorldModelEnsemble("dnn_residual", 3, 2, system="pendulum", seed=0)
    ensemble.set_elites([2, 0])
    start = th.randn(64, 3, dtype=ensemble.obs_mean.dtype)

    def policy(obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:  # deterministic, depends on the state
        return th.tanh(obs[:, :1]), th.zeros(len(obs))

    trajectory = imagine(ensemble, start, policy, 4, th.Generator().manual_seed(0))
    assert trajectory.states.shape == (5, 64, 3) and trajectory.actions.shape == (4, 64, 1)
    followed = set()
    for index in range(3):
        alone = imagine(ensemble.member(index), start, policy, 4).states
        same = th.isclose(alone, trajectory.states, atol=1e-5).all(-1).all(0)  # (B,): the whole trajectory
        followed |= {index} if bool(same.any()) else set()
        if index == 1:  # not an elite
            assert not same.any()
    assert followed == {0, 2}  # each trajectory is one elite's, from start to end, and both elites are drawn


def test_imagine_reaches_the_policy_through_every_world_model():
    for name in WORLD_MODELS:
        model = make_world_model(name, system="pendulum")
        start = th.randn(8, 3)
        weight = th.zeros(1, 3, requires_grad=True)

        def policy(obs: th.Tensor, weight=weight) -> tuple[th.Tensor, th.Tensor]:
            return th.tanh(obs.float() @ weight.T + 0.3), th.zeros(len(obs))

        trajectory = imagine(model, start, policy, 3)
        (grad,) = th.autograd.grad(trajectory.states[-1].sum(), weight, allow_unused=True)
        if name == "hgn":  # no action input: the policy cannot move the states
            assert grad is None
        else:
            assert float(grad.abs().sum()) > 0.0, name


def test_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="imagination_horizon must be an integer of at least 1"):
        make(imagination_horizon=0)
    with pytest.raises(ValueError, match="return_lambda must be in"):
        make(return_lambda=1.5)
    with pytest.raises(ValueError, match="n_elites"):
        make(ensemble_size=2, n_elites=3)
    with pytest.raises(UnsupportedSpaceError, match="Discrete action spaces are not supported"):
        ACHGNDreamer("MlpPolicy", "CartPole-v1")
    dyna = ACHGNDyna("MlpPolicy", "pendulum", world_model="dnn", ensemble_size=1, n_elites=1)
    dyna.save(tmp_path / "dyna")
    with pytest.raises(WorldModelMismatchError, match=r"ACHGNDyna\.load"):
        ACHGNDreamer.load(tmp_path / "dyna")


def test_defaults_are_the_reference_learner():
    agent = ACHGNDreamer("MlpPolicy", "pendulum")
    assert (agent.imagination_horizon, agent.gamma, agent.return_lambda, agent.entropy_coef) == (16, 0.99, 0.95, 1e-4)
    assert (agent.buffer_size, agent.learning_starts, agent.batch_size) == (100_000, 10_000, 64)
    assert agent.model_batch_size == 64
    assert agent.model_gradient_steps / agent.model_train_freq == 10  # world-model updates per step
    assert agent.gradient_steps / agent.train_freq.frequency == 1  # behaviour updates per step
    assert (agent.target_update_interval, agent.max_grad_norm, agent.learning_rate) == (100, 100.0, 3e-4)
    assert isinstance(agent.actor.optimizer, th.optim.AdamW) and isinstance(agent.critic.optimizer, th.optim.AdamW)
    assert [layer.out_features for layer in agent.critic.value_net if isinstance(layer, th.nn.Linear)] == [256, 256, 1]
    assert agent.model_learning_starts == agent.learning_starts and agent.ensemble_size == 1


def test_speed_section_times_both_agents_at_one_update_per_step(tmp_path):
    kwargs = {"imagination_horizon": 2, "batch_size": 16, "policy_kwargs": {"net_arch": [16, 16]}}
    tiny = [
        "--only", "dreamer", "--repeats", "2", "--dreamer-world-models", "dnn", "--dreamer-model-updates", "2",
        "--dreamer-model-train-freq", "10", "--dreamer-steps", "20", "--dreamer-learning-starts", "30",
        "--dreamer-kwargs", *format_assignments(kwargs), "--output", str(tmp_path),
    ]  # fmt: skip
    result = speed.main(tiny)["dreamer"]
    settings = result["settings"]
    assert settings["model_updates_per_step"] == 2 and settings["imagination_horizon"] == 2
    assert {"batch_size", "policy_kwargs", "learning_starts", "gradient_steps"} <= set(settings["sac_keywords"])
    assert "imagination_horizon" not in settings["sac_keywords"]
    assert all(len(runs) == 2 and min(runs) > 0 for runs in result["runs"].values())
    assert result["ratio_vs_sac"]["dnn"] == pytest.approx(
        statistics.median(result["runs"]["dnn"]) / statistics.median(result["runs"]["sac"])
    )
    ms, ratio = result["dreamer_ms_per_step"]["dnn"], result["ratio_vs_sac"]["dnn"]
    assert "| ACHGNDreamer | dnn" in (tmp_path / "speed.md").read_text()
    assert f"{ms:.2f}" in (tmp_path / "speed.md").read_text() and f"{ratio:.2f}x" in (tmp_path / "speed.md").read_text()
    with pytest.raises(ValueError, match="multiple of model_train_freq"):
        bench_dreamer_step_cost(steps=100, model_train_freq=30)


def test_a_task_without_a_reward_function_learns_through_the_learned_reward_head():
    # Swimmer-v5 ships no closed form here: the reward head is trained at each refit, and the
    # actor's gradient goes through it (and the model) without moving its weights.
    agent = make(env="Swimmer-v5", imagination_horizon=1, entropy_coef=0.0)
    assert agent.reward_source == "learned"
    initial = state(agent.reward_head)
    agent.learn(70)
    trained_head = state(agent.reward_head)
    assert any(not th.equal(initial[key], trained_head[key]) for key in initial)  # fitted on real transitions
    start = th.as_tensor(agent.replay_buffer.observations[:16, 0])
    agent.actor.optimizer.step = lambda: None
    agent.reward_head.zero_grad(set_to_none=True)  # its own training's gradients
    assert agent.behaviour_update(start)
    assert any(float(parameter.grad.abs().sum()) > 0 for parameter in agent.actor.parameters())
    assert all(parameter.grad is None for parameter in agent.reward_head.parameters())
    assert_same(state(agent.reward_head), trained_head)
