# CrossQ hyperparameters in rl_zoo3's format, for `python -m sb3_achgn.train --algo crossq --env <name>`.
#
# The model-free baseline of achgn_dyna_crossq.yml (every entry equals its CrossQ part; tests/test_zoo.py).
# CrossQ's own defaults (1 update per step, learning rate 1e-3, policy delay 3, batch renormalization), as rl_zoo3
# uses them; Pendulum-v1 is rl_zoo3's own entry (crossq.yml in rl_zoo3's hyperparams). rl_zoo3 has no entry for
# the seven systems or InvertedPendulum-v5 / InvertedDoublePendulum-v5: they get its default with sac.yml's
# budgets and 1000 random steps first. Override any key with `--hyperparams key:value`, the budget with `-n`.
# PyYAML reads 1e5 as a string: `!!float`.

default: &crossq
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 1000

# The seven systems (1000-step episodes, returns in [0, 1000]), keyed by their registered ids.
sb3_achgn/Pendulum-v0:
  <<: *crossq
  n_timesteps: !!float 1e5

sb3_achgn/Reacher-v0:
  <<: *crossq
  n_timesteps: !!float 1e5

sb3_achgn/CartPole-v0:
  <<: *crossq
  n_timesteps: !!float 1e5

sb3_achgn/Acrobot-v0:
  <<: *crossq
  n_timesteps: !!float 2e5

sb3_achgn/Cart2Pole-v0:
  <<: *crossq
  n_timesteps: !!float 2e5

sb3_achgn/Cart3Pole-v0:
  <<: *crossq
  n_timesteps: !!float 3e5

sb3_achgn/Acro3Bot-v0:
  <<: *crossq
  n_timesteps: !!float 3e5

# Gymnasium tasks.
Pendulum-v1:
  <<: *crossq
  learning_starts: 100  # rl_zoo3's entry keeps the agent's own 100
  n_timesteps: 20000
  policy_delay: 2
  policy_kwargs: "dict(net_arch=[256, 256])"

InvertedPendulum-v5:
  <<: *crossq
  n_timesteps: !!float 1e5

InvertedDoublePendulum-v5:
  <<: *crossq
  n_timesteps: !!float 3e5
