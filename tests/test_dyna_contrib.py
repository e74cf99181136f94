"""The Dyna over sb3-contrib's CrossQ and TQC: one mixin, exact save/load, CrossQ's joint pass over mixed batches."""

import copy

import numpy as np
import pytest
import torch as th
from sb3_contrib import TQC, CrossQ
from stable_baselines3 import SAC
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from test_dyna import FAST

from sb3_achgn.dyna import ACHGNDyna, ACHGNDynaCrossQ, ACHGNDynaTQC, DynaMixin, MixedSampler, WorldModelMismatchError

AGENTS = {"crossq": (ACHGNDynaCrossQ, CrossQ), "tqc": (ACHGNDynaTQC, TQC)}
# The tiny Dyna of test_dyna with a small dnn_residual ensemble; TQC's quantile critics kept small too.
SETTINGS = {**FAST, "ensemble_size": 2, "n_elites": 2, "world_model": "dnn_residual"}
AGENT_SETTINGS = {"crossq": {}, "tqc": {"policy_kwargs": {"net_arch": [32, 32], "n_quantiles": 5}}}


pytestmark = pytest.mark.usefixtures("one_thread")


def make(name: str, env: str = "Pendulum-v1", **kwargs):
    cls, _ = AGENTS[name]
    return cls("MlpPolicy", env, **{**SETTINGS, **AGENT_SETTINGS[name], **kwargs})


def state(module: th.nn.Module) -> dict[str, th.Tensor]:
    return {key: value.detach().clone() for key, value in module.state_dict().items()}


def is_batch_norm_statistic(key: str) -> bool:
    """sb3-contrib's BatchRenorm buffers: running mean and variance, and its step count."""
    return key.endswith(("ra_mean", "ra_var", "steps"))


def assert_same(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        th.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def test_every_agent_carries_the_same_dyna_code():
    for cls in (ACHGNDyna, ACHGNDynaCrossQ, ACHGNDynaTQC):
        assert cls.__mro__[1] is DynaMixin  # the mixin first, then the agent
        for method in ("train", "save", "_refit", "imagine", "_setup_model"):
            assert getattr(cls, method) is getattr(DynaMixin, method)
    assert {"policy_delay", "world_model", "real_ratio", "learning_rate"} <= ACHGNDynaCrossQ.keywords()
    assert "top_quantiles_to_drop_per_net" in ACHGNDynaTQC.keywords() and "policy_delay" not in ACHGNDyna.keywords()
    assert "tau" not in DynaMixin.keywords() and "world_model" in DynaMixin.keywords()
    assert ACHGNDyna("MlpPolicy", "Pendulum-v1", world_model="dnn").gradient_steps == 10  # unchanged for SAC users
    assert ACHGNDynaCrossQ("MlpPolicy", "Pendulum-v1", world_model="dnn").gradient_steps == 1  # CrossQ's own
    assert ACHGNDynaTQC("MlpPolicy", "Pendulum-v1", world_model="dnn").gradient_steps == 1


@pytest.mark.parametrize("name", list(AGENTS))
def test_learns_imagines_and_save_load_is_exact(name, tmp_path):
    model = make(name)
    before = state(model.world_model)
    model.learn(250)
    assert model.last_refit is not None and model.imagined_buffer.size() > 0
    assert any(not th.equal(before[key], value) for key, value in state(model.world_model).items())
    model.save(tmp_path / "agent")
    cls, base = AGENTS[name]
    loaded = cls.load(tmp_path / "agent")  # no env: everything from the archive
    assert type(loaded) is cls and loaded.world_model_name == "dnn_residual" and loaded.reward_source == "closed_form"
    assert_same(state(loaded.policy), state(model.policy))  # CrossQ's batch-renormalization statistics included
    assert_same(state(loaded.world_model), state(model.world_model))
    obs = model.replay_buffer.observations[:32, 0]
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    actions = th.as_tensor(model.replay_buffer.actions[:32, 0])
    predictions = []
    for agent in (model, loaded):
        agent._elite_generator.manual_seed(0)
        predictions.append(agent.model_env.predict(th.as_tensor(obs), actions)[0])
    th.testing.assert_close(predictions[0], predictions[1], rtol=0, atol=0)
    plain = base.load(tmp_path / "agent")  # the plain agent reads the Dyna agent's actor and critics
    np.testing.assert_array_equal(plain.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])

    loaded.set_env(model.get_env())
    loaded.learn(100, reset_num_timesteps=False)  # and keeps learning
    assert loaded.num_timesteps == 350
    assert any(
        not th.equal(a, b) for a, b in zip(state(loaded.policy).values(), state(model.policy).values(), strict=True)
    )


def test_an_archive_of_another_dyna_agent_is_refused_clearly(tmp_path):
    ACHGNDyna("MlpPolicy", "Pendulum-v1", world_model="dnn", ensemble_size=1, n_elites=1).save(tmp_path / "sac_dyna")
    with pytest.raises(WorldModelMismatchError, match=r"saved by ACHGNDyna, not ACHGNDynaCrossQ.*ACHGNDyna\.load"):
        ACHGNDynaCrossQ.load(tmp_path / "sac_dyna")
    CrossQ("MlpPolicy", "Pendulum-v1").save(tmp_path / "crossq")
    with pytest.raises(WorldModelMismatchError, match="not an archive of a model-based agent"):
        ACHGNDynaCrossQ.load(tmp_path / "crossq")
    with pytest.raises(WorldModelMismatchError, match="saved by ACHGNDyna, not ACHGNDynaTQC"):
        ACHGNDynaTQC.load(tmp_path / "sac_dyna")
    assert isinstance(SAC.load(tmp_path / "sac_dyna"), SAC)


def test_imagination_leaves_crossq_batch_norm_statistics_alone():
    model = make("crossq")
    model.learn(200)
    bn = {key: value for key, value in state(model.actor).items() if is_batch_norm_statistic(key)}
    assert any(key.endswith("ra_mean") for key in bn)  # CrossQ's actor has batch renormalization
    model.policy.set_training_mode(True)  # as train() leaves it
    rollout = model.imagine(64)
    assert len(rollout) > 0
    after = {key: value for key, value in state(model.actor).items() if key in bn}
    assert_same(after, bn)


class FixedBatch:
    """A replay buffer that returns one given batch (the hand-built mixed batch)."""

    def __init__(self, batch: ReplayBufferSamples) -> None:
        self.batch = batch

    def sample(self, batch_size: int, env=None) -> ReplayBufferSamples:
        assert batch_size == len(self.batch.observations)
        return self.batch


def crossq_update(model: ACHGNDynaCrossQ, start: dict, buffer) -> dict[str, th.Tensor]:
    """One of CrossQ's own gradient steps from the state ``start`` on ``buffer``; the state after it."""
    model.set_parameters(copy.deepcopy(start["parameters"]), exact_match=True)
    with th.no_grad():
        model.log_ent_coef.copy_(start["log_ent_coef"])
    model._n_updates = start["n_updates"]
    real = model.replay_buffer
    model.replay_buffer = buffer
    th.manual_seed(11)
    try:
        CrossQ.train(model, 1, batch_size=32)
    finally:
        model.replay_buffer = real
    return state(model.policy)


def test_a_mixed_batch_through_crossq_equals_the_same_batch_built_by_hand():
    model = make("crossq", real_ratio=0.5, policy_delay=1)
    model.learn(250)
    assert model.imagined_buffer.size() > 0
    start = {
        "parameters": copy.deepcopy(model.get_parameters()),
        "log_ent_coef": model.log_ent_coef.detach().clone(),
        "n_updates": model._n_updates,
    }
    np.random.seed(5)  # noqa: NPY002 -- SB3's buffers sample with numpy's global generator
    mixed = crossq_update(model, start, MixedSampler(model.replay_buffer, model.imagined_buffer, 0.5, model.gamma))

    np.random.seed(5)  # noqa: NPY002  the same draws, in the sampler's order: the imagined half first, then the real half
    imagined = model.imagined_buffer.sample(16)
    real = model.replay_buffer.sample(16)
    by_hand = ReplayBufferSamples(*(th.cat([r, i], 0) for r, i in zip(real[:5], imagined[:5], strict=True)))
    assert_same(crossq_update(model, start, FixedBatch(by_hand)), mixed)  # critic, actor and their BN statistics

    real_only = ReplayBufferSamples(*(th.cat([r, r], 0) for r in real[:5]))  # the imagined rows matter
    changed = crossq_update(model, start, FixedBatch(real_only))
    assert any(not th.equal(changed[key], mixed[key]) for key in mixed)
    assert any(key.endswith("ra_mean") and not th.equal(changed[key], mixed[key]) for key in mixed)
