# The three-step curriculum (thesis Algorithm 3). Every step script reads this file; the
# defaults are the real job on Reacher (`make run`), tests shrink them with overrides.
# `task=racecar` (or ant) picks a task: its file in task/ sets env.task and the values that
# differ per task (Step I's budget, the planners, the DAgger rounds, the evaluation).
defaults:
  - _self_
  - task: reacher

seed: 0
run_dir: outputs/curriculum/${env.task}_seed${seed}  # artifacts and checkpoints; reruns resume
resume: auto  # auto: a rerun in run_dir with other values refuses; force: go on with them
num_threads: 1  # torch intra-op threads: the networks are small, the CPU is shared

env:
  task: ???  # set by task/<name>.yaml: reacher | racecar | ant
  settings: ???  # the task file loaded; must equal env.task (choose tasks with task=...)
  device:

collector:  # Step I: SAC on the constraint-free twin
  frames_per_batch: 500
  num_workers: 1  # >1: TorchRL's MultiSyncCollector over that many local processes

replay_buffer:
  size: ${collector.total_frames}  # every transition of Step I is kept for the model
  batch_size: 256
  hindsight_ratio: 0.0  # share of each SAC batch relabelled with a goal reached later (HER; goal tasks)

optim:
  utd_ratio: 0.5
  gamma: 0.99
  lr: 3.0e-4
  target_update_polyak: 0.995
  alpha_init: 1.0

network:
  hidden_sizes: [256, 256]
  activation: relu
  task_features: true  # add the task's derived inputs (Racecar: goal/obstacles in the car's frame)
  free_inputs: task  # pi_free and its critics read: task (the raw entries + task features) | egocentric (the task's free features alone)
  safe_hidden_sizes: [128, 128]   # pi_safe (deterministic, trained by imitation)
  safe_inputs: task  # pi_safe reads: task (what pi_free reads) | safety (the task's safety features alone)
  choice_hidden_sizes: [64, 64]   # the mixture's choice module
  choice_inputs: task  # the choice reads: task (what pi_free reads) | egocentric (the task's choice features alone)

dynamics:
  hidden_sizes: [200, 200, 200]
  ensemble_size: 1
  lr: 1.0e-3
  batch_size: 256
  max_epochs: 100
  patience: 5
  val_fraction: 0.1

planner:
  potential_eps: 1.0e-3
  open_loop: true          # execute a predicted-safe plan without replanning
  open_loop_tolerance: 0.5 # ... while observed states stay this close (in model delta stds)
  proposal: free           # candidates from pi_free + noise ("free") or uniform ("uniform")
  proposal_noise: 0.3
  proposal_fraction: 0.5   # the rest of the candidates are uniform action sequences
  elite_fraction: 0.05     # act on the mean of the best 5 % of the plans where predicted safe
  sampling: colored        # sampled sequences: uniform, gaussian (CEM's first iteration) or colored (iCEM noise)

safeguard:  # Step II: DAgger into pi_safe
  beta: 0.5           # probability that the expert acts in round i is beta**i
  epochs: 20
  prior_states: 0     # Step I states labelled by the expert's plan, trained on with DAgger's (0: the thesis)
  imagined_states: 0  # per round: states of pi_safe rolled through the model, labelled by the expert (0: the thesis)
  imagined_horizon: 50  # steps of each of those imagined rollouts
  imagined_starts: round  # they start from: round (its real states) | step1 (Step I's states) | mixed (half each)

mixture:  # Step III: choice imitation
  safety_weight: 1.0  # reward = task_reward + weight * potential field
  safe_class_weight: 5.0  # weight of the (rare) SAFE labels in the choice imitation loss
  detour_class_weight: 1.0  # weight of each detour's labels (mixture.detours), like FREE's by default
  safe_threshold: 0.5  # choose pi_safe where p(SAFE) > this (0.5: the argmax, the thesis)
  free_threshold:  # choose pi_free only where p(FREE) > this, else among the others (null: the argmax)
  safety_margin:  # the choice MPC's margin (null: planner.safety_margin); larger: earlier SAFE labels
  first_choice: best  # ChoicePlanner rule: best (the thesis) | committed (a first choice whose constant sequence is predicted safe)
  sequences: random  # the choice MPC's candidates: random (the thesis) | switches (every one-switch sequence first)
  shield_fallback: pi_safe  # the shielded evaluation's fallback: pi_safe | planner (pi_safe where predicted safe, else Step II's planner)
  detours: []  # angles (degrees): pi_free on its goal turned by each, further sub-policies ([]: the thesis' two; goal tasks)
  hold_steps: 0  # keep a SAFE choice this many further steps (0: the thesis' per-step choice)
  prior_states: 0  # Step I states labelled by the model (SAFE where pi_free alone is predicted unsafe), trained on with DAgger's
  handover_states: 0  # pi_safe fine-tuned first on about this many imagined handovers, labelled by Step II's expert (0: the thesis)
  handover_horizon: 20  # pi_safe's steps after each imagined handover
  handover_rounds: 2  # DAgger rounds of those in the learned model (each labels handover_states)
  handover_epochs:  # epochs of pi_safe's refit on those (null: mixture.epochs)
  handover_near_weight: 0.0  # labels weighted 1 + this * exp(-distance / scale) (0: unweighted)
  handover_near_scale: 0.25  # that scale, in the constraint's distance units (m on Racecar)
  beta: 0.5
  epochs: 20

eval:
  checkpoint_every: 1  # collector batches between Step I checkpoints

logger:
  backend: csv  # csv | wandb (offline unless WANDB_MODE says otherwise) | tensorboard | ""
  project: torchrl_safe
  wandb_mode: offline

debug:
  stop_after_frames:  # simulate an interruption (tests): exit after this many Step I frames

hydra:
  run:
    dir: ${run_dir}/hydra
  job:
    chdir: false
