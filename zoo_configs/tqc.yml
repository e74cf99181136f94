# TQC hyperparameters in rl_zoo3's format, for `python -m sb3_achgn.train --algo tqc --env <name>`.
#
# The model-free baseline of achgn_dyna_tqc.yml (every entry equals its TQC part; tests/test_zoo.py). TQC's own
# defaults (1 update per step, 2 critics of 25 quantiles, 2 dropped per net), as rl_zoo3 uses them; Pendulum-v1 is
# rl_zoo3's own entry (tqc.yml in rl_zoo3's hyperparams). rl_zoo3 has no entry for the seven systems or
# InvertedPendulum-v5 / InvertedDoublePendulum-v5: they get its default with sac.yml's budgets and 1000 random
# steps first. Override any key with `--hyperparams key:value`, the budget with `-n`. PyYAML reads 1e5 as a
# string: `!!float`.

default: &tqc
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 1000

# The seven systems (1000-step episodes, returns in [0, 1000]), keyed by their registered ids.
sb3_achgn/Pendulum-v0:
  <<: *tqc
  n_timesteps: !!float 1e5

sb3_achgn/Reacher-v0:
  <<: *tqc
  n_timesteps: !!float 1e5

sb3_achgn/CartPole-v0:
  <<: *tqc
  n_timesteps: !!float 1e5

sb3_achgn/Acrobot-v0:
  <<: *tqc
  n_timesteps: !!float 2e5

sb3_achgn/Cart2Pole-v0:
  <<: *tqc
  n_timesteps: !!float 2e5

sb3_achgn/Cart3Pole-v0:
  <<: *tqc
  n_timesteps: !!float 3e5

sb3_achgn/Acro3Bot-v0:
  <<: *tqc
  n_timesteps: !!float 3e5

# Gymnasium tasks.
Pendulum-v1:
  <<: *tqc
  learning_starts: 100  # rl_zoo3's entry keeps the agent's own 100
  n_timesteps: 20000
  learning_rate: !!float 1e-3

InvertedPendulum-v5:
  <<: *tqc
  n_timesteps: !!float 1e5

InvertedDoublePendulum-v5:
  <<: *tqc
  n_timesteps: !!float 3e5
