# MBPO (thesis Algorithm 2; Janner et al., 2019, arXiv:1906.08253) on HalfCheetah: Figures 3.3
# (return vs real steps) and 3.4 (the model's validation loss). MBPO's own HalfCheetah settings
# are in the comments; the defaults are sized for a shared 2-core CPU (docs/model_learning.md),
# and the tests shrink them further with overrides.
seed: 0
run_dir: outputs/model_learning/mbpo/${env.env_id}_seed${seed}
resume: auto  # auto: a rerun in run_dir with other values refuses; force: go on with them
num_threads: 1

env:
  env_id: HalfCheetah-v5  # HalfCheetah-v5 | Swimmer-v5 | Hopper-v5

collector:
  total_steps: 20000      # real env steps in all (about 55 min on one core here)
  init_random_steps: 5000  # uniformly random actions first (MBPO's)
  steps_per_epoch: 1000   # an epoch: evaluation, curve point and checkpoint at its end (MBPO: 1000)

model:  # the probabilistic ensemble
  hidden_sizes: [200, 200, 200, 200]  # MBPO's
  ensemble_size: 5        # MBPO: 7 (with 5 elites); 5 members cost 5/7 of the fits and rollouts
  lr: 1.0e-3
  weight_decay: 5.0e-5
  batch_size: 256
  # per refit, warm-started from the last weights (MBPO: until no gain). 10 stopped every
  # refit before the validation loss did and SAC's Q overestimated the model's next states
  # (docs/model_learning.md)
  max_epochs: 40
  patience: 5             # MBPO: 5 epochs without validation gain
  val_fraction: 0.2       # MBPO's holdout ratio
  train_every: 500        # real steps between refits (MBPO: 250)

rollout:
  per_step: 400           # branched rollouts per real step (MBPO: 400)
  # branch per_step * branch_every rollouts every branch_every real steps: 1 is Algorithm 2
  # as written; MBPO's code branches a whole refit period's rollouts at once (every 250);
  # one batched call amortises the per-call overhead of the model and the policy
  branch_every: 50
  horizon: 1              # k (MBPO's HalfCheetah: 1)
  # [epoch_a, epoch_b, k_a, k_b]: k grows linearly from k_a to k_b between those epochs
  horizon_schedule:
  retain_epochs: 1        # epochs of rollouts the model buffer keeps (MBPO's HalfCheetah: 1)

sac:
  hidden_sizes: [256, 256]
  activation: relu
  utd: 10                 # SAC updates per real step (MBPO's HalfCheetah: 40); ~18 ms each here
  batch_size: 256
  real_ratio: 0.05        # share of real rows in a minibatch (MBPO: 0.05)
  gamma: 0.99
  lr: 3.0e-4
  target_update_polyak: 0.995
  alpha_init: 1.0
  target_entropy: -3      # the temperature's entropy target (MBPO's HalfCheetah); empty:
                          # TorchRL's -|A| (-6 here)

eval:
  episodes: 1             # deterministic real episodes at every epoch's end
  horizon: 1000

logger:
  backend: csv
  project: torchrl_safe
  wandb_mode: offline

debug:
  stop_after_iterations:  # simulate an interruption (tests): exit after this many epochs

hydra:
  run:
    dir: ${run_dir}/hydra
  job:
    chdir: false
