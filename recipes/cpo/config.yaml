# CPO (Achiam et al., 2017) on a constrained task: the model-free baseline of Figures 4.6/4.8.
# The defaults are the real job on Reacher; the tests shrink them with overrides.
defaults:
  - _self_
  - task: reacher

seed: 0
run_dir: outputs/cpo/${env.task}_seed${seed}  # curve.json, summary.json, checkpoints; reruns resume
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

optim:
  gamma: 0.99
  lmbda: 0.95
  cost_gamma: 0.99
  cost_lmbda: 0.95
  max_kl: 0.01       # trust-region size delta
  damping: 0.1
  cg_iters: 10
  max_backtracks: 15
  backtrack_coeff: 0.8
  critic_lr: 1.0e-3
  critic_epochs: 10
  critic_minibatch_size: 250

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
