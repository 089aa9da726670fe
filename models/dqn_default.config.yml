env_id: KukaPick-v0
obs_mode: state
policy: default
n_envs: 1
seed: 0
total_timesteps: 250000
hyperparams:
  n_timesteps: 250000.0
  policy: MlpPolicy
  learning_rate: 0.001
  buffer_size: 100000
  learning_starts: 2000
  batch_size: 128
  gamma: 0.97
  target_update_interval: 1000
  train_freq: 4
  gradient_steps: 1
  exploration_fraction: 0.3
  exploration_final_eps: 0.02
  policy_kwargs:
    net_arch:
    - 64
    - 64
