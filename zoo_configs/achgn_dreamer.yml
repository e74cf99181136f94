# ACHGNDreamer hyperparameters in rl_zoo3's format, for `python -m sb3_achgn.train --algo achgn_dreamer --env <name>`.
#
# The reference learner of the AC-HGN paper's RL protocol (Ramesh & Ravindran 2023; docs/dreamer.md), every number
# written out so that each run's config.yml records it: K = 10 random episodes of the paper's 1000-step systems,
# a 1e5 replay buffer, 10 world-model updates per environment step (1e4 per 1000-step episode, no early stopping),
# 1 behaviour update per step from 64 replay states imagined 16 steps ahead, λ-returns with gamma 0.99 and λ 0.95.
# Ten model updates per step are heavy on a CPU: lower `model_gradient_steps` (per `model_train_freq` steps) with
# `--hyperparams model_gradient_steps:2000`. Override any key with `--hyperparams key:value`, the budget with `-n`.
# PyYAML reads 1e5 as a string: such numbers need `!!float`.

default: &dreamer
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  # -- behaviour learning through the model
  learning_starts: 10000
  buffer_size: 100000
  batch_size: 64
  gamma: 0.99
  return_lambda: 0.95
  imagination_horizon: 16
  entropy_coef: 0.0001
  learning_rate: 0.0003
  max_grad_norm: 100.0
  target_update_interval: 100
  train_freq: 1
  gradient_steps: 1
  # -- the world model: one AC-HGN, refit every episode with 10 updates per step; null is the constructor's default,
  #    the best measured AC-HGN form for the task (AC-HGN in its coordinates; the mechanical AC-HGN with a cart)
  world_model: null
  ensemble_size: 1
  n_elites: 1
  model_train_freq: 1000
  model_gradient_steps: 10000
  model_batch_size: 64
  model_window: 4
  model_patience: 0
  model_refit_patience: null  # the same for every refit: no early stopping

# The seven systems (1000-step episodes, returns in [0, 1000]), keyed by their registered ids.
sb3_achgn/Pendulum-v0:
  <<: *dreamer

sb3_achgn/Reacher-v0:
  <<: *dreamer

sb3_achgn/CartPole-v0:
  <<: *dreamer

sb3_achgn/Acrobot-v0:
  <<: *dreamer
  n_timesteps: !!float 2e5

sb3_achgn/Cart2Pole-v0:
  <<: *dreamer
  n_timesteps: !!float 2e5

sb3_achgn/Cart3Pole-v0:
  <<: *dreamer
  n_timesteps: !!float 3e5

sb3_achgn/Acro3Bot-v0:
  <<: *dreamer
  n_timesteps: !!float 3e5

# Gymnasium tasks: imagined rewards and terminations from the closed forms of sb3_achgn.envs.task_functions.
# Pendulum-v1's episodes are 200 steps: 10 random episodes are 2000 steps, and a refit every episode is 2000 updates.
Pendulum-v1:
  <<: *dreamer
  n_timesteps: 20000
  learning_starts: 2000
  model_train_freq: 200
  model_gradient_steps: 2000

InvertedPendulum-v5:
  <<: *dreamer

InvertedDoublePendulum-v5:
  <<: *dreamer
  n_timesteps: !!float 3e5
