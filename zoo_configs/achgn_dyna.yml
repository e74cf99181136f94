# ACHGNDyna hyperparameters in rl_zoo3's format, for `python -m sb3_achgn.train --algo achgn_dyna --env <name>`.
#
# ACHGNDyna is SAC plus a world model: the SAC keys of every entry equal those of the same entry in sac.yml
# (tests/test_zoo.py checks it), so a comparison with plain SAC is fair: both make 10 updates per environment step.
# The Dyna keys are ACHGNDyna's defaults, written out so that each run's config.yml records them; they were chosen
# on Pendulum-v1 (docs/dyna.md, "Defaults"), not per system.
# Override any key with `--hyperparams key:value` (e.g. `world_model:"'dnn'"`), the budget with `-n`.
# PyYAML reads 1e5 as a string: such numbers need `!!float`.

default: &dyna
  # -- SAC (as in sac.yml)
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 1000
  gradient_steps: 10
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
  #    each SAC batch real (MBPO's 5 % learned slower than SAC on Pendulum-v1: docs/dyna.md, "Defaults")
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

# Gymnasium tasks: no physics spec; imagined rewards and terminations come from the closed forms of
# sb3_achgn.envs.task_functions (Pendulum-v1, InvertedPendulum-v5, InvertedDoublePendulum-v5).
# The settings of the committed Pendulum-v1 benchmark (docs/results/rl-pendulum-v1-mbpo): 250 random steps first.
# These entries name the paper's AC-HGN (world_model 'achgn', whose GECO thresholds the tuner tunes from them); at
# these settings it is not faster than SAC. What `make run` trains, and what ACHGNDyna builds with no world model
# named, is AC-HGN in the task's coordinates (docs/dyna.md, "The default world model"):
#   --hyperparams world_model:None world_model_kwargs:"{}" ensemble_size:None n_elites:None
Pendulum-v1:
  <<: *dyna
  n_timesteps: 5000
  learning_starts: 250
  model_learning_starts: 250

InvertedPendulum-v5:
  <<: *dyna
  n_timesteps: !!float 1e5

InvertedDoublePendulum-v5:
  <<: *dyna
  n_timesteps: !!float 3e5
