# DQN hyperparameters in rl-baselines3-zoo's format (one block per env id); kukapick train reads the
# same file, and `python -m rl_zoo3.train --algo dqn --env KukaPick-v0 --gym-packages kukapick
# --conf-file agents/hyperparams/dqn.yml` trains with it too.
KukaPick-v0:
  n_timesteps: !!float 2.5e5
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  buffer_size: 100000
  learning_starts: 2000
  batch_size: 128
  gamma: 0.97
  target_update_interval: 1000
  train_freq: 4
  gradient_steps: 1
  exploration_fraction: 0.3
  exploration_final_eps: 0.02
  policy_kwargs: "dict(net_arch=[64, 64])"
