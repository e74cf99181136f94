# Best of Optuna study 'pendulum-geco' (docs/results/tune/pendulum/study.log): trial 5, validation MAE 0.00346554, preset fast (mae objective).
# This entry replaces the one of zoo_configs/achgn_dyna.yml as it is (the world model's keys are the tuned ones).
# For the supervised benchmark: python -m sb3_achgn.benchmarks.supervised --systems pendulum --models achgn_act --world-model-kwargs docs/results/tune/pendulum/best.yml
sb3_achgn/Pendulum-v0:
  n_timesteps: 100000.0
  policy: MlpPolicy
  learning_starts: 1000
  world_model: achgn_act
  world_model_kwargs:
    latent_dim: 8
    hidden_sizes: [128, 128]
    hamiltonian_sizes: [128, 128]
    k_reconstruction: 0.02
    geco_kwargs: {alpha: 0.99, nu: 0.1}
    k_action: 12.12
  model_train_freq: 250
  model_gradient_steps: 100
  model_batch_size: 64
  model_window: 16
  model_learning_starts: 1000
  rollout_horizon: 1
  rollout_batch_size: 400
  model_buffer_size: 5
  real_ratio: 0.5
