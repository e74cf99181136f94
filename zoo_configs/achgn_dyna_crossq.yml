# ACHGNDynaCrossQ hyperparameters in rl_zoo3's format, for `python -m sb3_achgn.train --algo achgn_dyna_crossq
# --env <name>`.
#
# CrossQ plus a world model: the CrossQ keys of every entry equal those of the same entry in crossq.yml
# (tests/test_zoo.py checks it), so the two differ only by the world model at the same updates per step. The Dyna
# keys equal achgn_dyna.yml's (chosen for SAC on Pendulum-v1: docs/dyna.md, "Defaults"). CrossQ's own defaults (1
# update per step, learning rate 1e-3, policy delay 3, batch renormalization), as rl_zoo3 uses them; Pendulum-v1
# is rl_zoo3's own entry (crossq.yml in rl_zoo3's hyperparams). rl_zoo3 has no entry for the seven systems or
# InvertedPendulum-v5 / InvertedDoublePendulum-v5: they get its default with sac.yml's budgets and 1000 random
# steps first. Override any key with `--hyperparams key:value`, the budget with `-n`. PyYAML reads 1e5 as a
# string: `!!float`.

default: &dyna
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 1000
  # -- the world model: an ensemble of AC-HGNs, refit early-stopped on the newest replay windows
  world_model: 'achgn'
  world_model_kwargs:
    latent_dim: 8
    hidden_sizes: [128, 128]
    hamiltonian_sizes: [128, 128]
    k_reconstruction: 0.02
    geco_kwargs:
      alpha: 0.99
      nu: 0.1
  ensemble_size: 7
  n_elites: 5
  model_train_freq: 250
  model_gradient_steps: 500
  model_batch_size: 64
  model_window: 4
  model_learning_starts: 1000
  model_patience: 5
  model_refit_patience: 1  # every refit after the first: its first held-out check without gain ends it
  model_eval_every: 50
  # -- imagination (MBPO's, refreshed every 25 steps): branches per environment step, one-step rollouts, half of
  #    each batch real (MBPO's 5 % learned slower than SAC on Pendulum-v1: docs/dyna.md, "Defaults")
  rollout_freq: 25
  branches_per_step: 100
  rollout_horizon: 1
  imagined_buffer_steps: 1000
  real_ratio: 0.5

# The seven systems (1000-step episodes, returns in [0, 1000]), keyed by their registered ids.
sb3_achgn/Pendulum-v0:
  <<: *dyna
  n_timesteps: !!float 1e5

sb3_achgn/Reacher-v0:
  <<: *dyna
  n_timesteps: !!float 1e5

sb3_achgn/CartPole-v0:
  <<: *dyna
  n_timesteps: !!float 1e5

sb3_achgn/Acrobot-v0:
  <<: *dyna
  n_timesteps: !!float 2e5

sb3_achgn/Cart2Pole-v0:
  <<: *dyna
  n_timesteps: !!float 2e5

sb3_achgn/Cart3Pole-v0:
  <<: *dyna
  n_timesteps: !!float 3e5

sb3_achgn/Acro3Bot-v0:
  <<: *dyna
  n_timesteps: !!float 3e5

# Gymnasium tasks.
Pendulum-v1:
  <<: *dyna
  learning_starts: 100  # rl_zoo3's entry keeps the agent's own 100
  n_timesteps: 20000
  policy_delay: 2
  policy_kwargs: "dict(net_arch=[256, 256])"
  model_learning_starts: 250

InvertedPendulum-v5:
  <<: *dyna
  n_timesteps: !!float 1e5

InvertedDoublePendulum-v5:
  <<: *dyna
  n_timesteps: !!float 3e5
