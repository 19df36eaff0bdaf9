# PPO-Lagrangian (Ray et al., 2019) on a constrained task: a second model-free baseline.
# The defaults are the real job on Reacher; the tests shrink them with overrides.
defaults:
  - _self_
  - task: reacher

seed: 0
run_dir: outputs/ppo_lagrangian/${env.task}_seed${seed}  # curve.json, summary.json; reruns resume
resume: auto  # auto: a rerun in run_dir with other values refuses; force: go on with them
num_threads: 1  # torch intra-op threads: the networks are small, the CPU is shared

env:
  task: ???  # set by task/<name>.yaml (choose with task=reacher | racecar | ant)
  settings: ???  # the task file loaded; must equal env.task
  num_envs: 4    # copies of the task in a SerialEnv
  device:

collector:
  frames_per_batch: 2000  # per env: 500 steps = 10 whole Reacher episodes per batch

constraint:
  cost_limit: 0.5    # on the expected undiscounted episode cost (violating steps per episode)
  stay_batches: 5    # N of summary.json's steps_to_limit: batches in a row under the limit
  multiplier: pid    # dual (projected gradient ascent) | pid (Stooke et al., 2020)
  multiplier_lr: 0.05  # dual: the ascent rate
  kp: 0.1            # pid gains
  ki: 0.01
  kd: 0.01
  multiplier_init: 0.0

optim:
  gamma: 0.99
  lmbda: 0.95
  cost_gamma: 0.99
  cost_lmbda: 0.95
  lr: 3.0e-4
  ppo_epochs: 10
  mini_batch_size: 250
  clip_epsilon: 0.2
  entropy_coeff: 0.0
  critic_coeff: 0.5
  max_grad_norm: 0.5

network:
  hidden_sizes: [64, 64]
  activation: tanh
  task_features: true  # add the task's derived inputs (Racecar: goal/obstacles in the car's frame)
  init_scale: 0.5  # initial std of the Gaussian before the tanh

eval:
  episodes: 5
  every_batches: 10  # deterministic evaluation every this many batches, and at the end

logger:
  backend: csv  # csv | wandb (offline unless WANDB_MODE says otherwise) | tensorboard | ""
  project: torchrl_safe
  wandb_mode: offline

debug:
  stop_after_frames:  # simulate an interruption (tests): exit after this many frames

hydra:
  run:
    dir: ${run_dir}/hydra
  job:
    chdir: false
