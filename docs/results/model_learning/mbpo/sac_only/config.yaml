# The config values mbpo's results depend on, stored when it started. A rerun in
# this run_dir with other values refuses to start unless resume=force.
seed: 0
env:
  env_id: HalfCheetah-v5
collector:
  total_steps: 15000
  init_random_steps: 5000
  steps_per_epoch: 1000
model:
  hidden_sizes:
  - 200
  - 200
  - 200
  - 200
  ensemble_size: 5
  lr: 0.001
  weight_decay: 5.0e-05
  batch_size: 256
  max_epochs: 40
  patience: 5
  val_fraction: 0.2
  train_every: 500
rollout:
  per_step: 400
  branch_every: 50
  horizon: 1
  horizon_schedule: null
  retain_epochs: 1
sac:
  hidden_sizes:
  - 256
  - 256
  activation: relu
  utd: 10
  batch_size: 256
  real_ratio: 1.0
  gamma: 0.99
  lr: 0.0003
  target_update_polyak: 0.995
  alpha_init: 1.0
  target_entropy: -3
eval:
  episodes: 1
  horizon: 1000
# end of the stored config
