# SAC hyperparameters in rl_zoo3's format, for `python -m sb3_achgn.train --algo sac --env <name>`.
#
# SB3's SAC defaults with 1000 random steps first: the baseline ACHGNDyna is compared with. Every entry here
# equals the SAC part of the same entry in achgn_dyna.yml (tests/test_zoo.py checks it), so the two algorithms
# differ only by the world model. Budgets are what a user would run; override them with `-n`.
# PyYAML reads 1e5 as a string: such numbers need `!!float`.

default: &sac
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 1000
  gradient_steps: 10

# The seven systems (1000-step episodes, returns in [0, 1000]), keyed by their registered ids.
sb3_achgn/Pendulum-v0:
  <<: *sac
  n_timesteps: !!float 1e5

sb3_achgn/Reacher-v0:
  <<: *sac
  n_timesteps: !!float 1e5

sb3_achgn/CartPole-v0:
  <<: *sac
  n_timesteps: !!float 1e5

sb3_achgn/Acrobot-v0:
  <<: *sac
  n_timesteps: !!float 2e5

sb3_achgn/Cart2Pole-v0:
  <<: *sac
  n_timesteps: !!float 2e5

sb3_achgn/Cart3Pole-v0:
  <<: *sac
  n_timesteps: !!float 3e5

sb3_achgn/Acro3Bot-v0:
  <<: *sac
  n_timesteps: !!float 3e5

# Gymnasium tasks.
# The settings of the committed Pendulum-v1 benchmark (docs/results/rl-pendulum-v1-mbpo): 250 random steps first.
Pendulum-v1:
  <<: *sac
  n_timesteps: 5000
  learning_starts: 250

InvertedPendulum-v5:
  <<: *sac
  n_timesteps: !!float 1e5

InvertedDoublePendulum-v5:
  <<: *sac
  n_timesteps: !!float 3e5
