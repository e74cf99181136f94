"""The Dreamer probe: its returns-to-go by hand, its evaluation episode the agent's own deterministic one, and the
training it probes untouched by the probing."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_achgn.benchmarks import dreamer_probe
from sb3_achgn.dreamer import ACHGNDreamer

pytestmark = pytest.mark.usefixtures("one_thread")

TINY = [
    "learning_starts=60", "model_train_freq=30", "model_gradient_steps=5", "model_eval_every=5",
    "imagination_horizon=3", "batch_size=16", "policy_kwargs={'net_arch': [32, 32]}",
]  # fmt: skip


def test_returns_to_go_by_hand():
    got = dreamer_probe.returns_to_go(np.array([1.0, 2.0, 3.0]), 0.5)
    np.testing.assert_allclose(got, [1 + 0.5 * (2 + 0.5 * 3), 2 + 0.5 * 3, 3.0, 0.0])


def test_probe_rows_match_the_agent_and_leave_its_training_alone(tmp_path):
    args = dreamer_probe.ProbeArgs(
        system="pendulum", world_model="dnn", seed=0, timesteps=90, every=45, output=tmp_path, kwargs=TINY
    )
    frame = dreamer_probe.run(args)
    assert list(frame["step"]) == [45, 90] and list(frame["refits"]) == [0, 1]
    assert np.isnan(frame["mae_16"].iloc[0]) and np.isfinite(frame["mae_16"].iloc[1])
    assert (tmp_path / "probe.png").stat().st_size > 0 and (tmp_path / "probe.csv").exists()
    # The same agent without the probe ends with the same weights: probing draws from no training stream.
    plain = ACHGNDreamer(
        "MlpPolicy", "sb3_achgn/Pendulum-v0", world_model="dnn", seed=0, device="cpu",
        **dreamer_probe.parse_assignments(TINY),
    )  # fmt: skip
    from stable_baselines3.common.env_util import make_vec_env

    plain.set_env(make_vec_env("sb3_achgn/Pendulum-v0", n_envs=1, seed=0))
    plain.learn(90)
    probed = ACHGNDreamer(
        "MlpPolicy", make_vec_env("sb3_achgn/Pendulum-v0", n_envs=1, seed=0), world_model="dnn", seed=0,
        device="cpu", **dreamer_probe.parse_assignments(TINY),
    )  # fmt: skip
    env = gym.make("sb3_achgn/Pendulum-v0")

    from stable_baselines3.common.callbacks import BaseCallback

    class Probe(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % 45 == 0:
                dreamer_probe.probe(probed, env, self.num_timesteps)
            return True

    probed.learn(90, callback=Probe())
    for a, b in zip(plain.actor.parameters(), probed.actor.parameters(), strict=True):
        th.testing.assert_close(a, b, rtol=0, atol=0)
    # The recorded return is the deterministic episode's, with the probe's seed.
    _, actions, rewards = dreamer_probe.evaluation_episode(probed, env, 10_000 + 90)
    row = dreamer_probe.probe(probed, env, 90)
    assert row["return"] == pytest.approx(rewards.sum())
    assert row["return_to_go"] == pytest.approx(
        dreamer_probe.returns_to_go(rewards, probed.gamma)[
            np.linspace(0, len(actions) - probed.imagination_horizon - 1, dreamer_probe.PROBE_STATES).astype(int)
        ].mean()
    )


def test_stopping_the_refits_keeps_the_first_model(tmp_path):
    args = dreamer_probe.ProbeArgs(
        system="pendulum", world_model="dnn", seed=0, timesteps=120, every=60, output=tmp_path, kwargs=TINY,
        stop_refits_at=61,
    )  # fmt: skip
    frame = dreamer_probe.run(args)
    assert list(frame["refits"]) == [0, 1]  # the refit at step 60 and none of those due at 90 and 120
