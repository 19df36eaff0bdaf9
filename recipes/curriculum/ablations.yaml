# The ablations of Figure 4.9 (thesis section 4.5), run by recipes/ablations/*.py. They start
# from the Step I (and, for ppo_switch, Step II) artifacts of a curriculum run: the same
# run_dir, task and seed as the curriculum's, whose config (and task group: task=...) they
# extend; this file sits beside it for that. Their results go to <run_dir>/ablation_<name>/.
defaults:
  - config
  - _self_

# The budgets below are the 8,000 real steps of Racecar's and Ant's Steps II+III (8 rounds of
# 1,000). Reacher's curriculum now takes 1,200 (6 rounds of 200): run its ablations with
#   ablation.alone_rounds=6 ablation.ppo_switch.total_frames=1200
#   ablation.ppo_switch.frames_per_batch=400 ablation.ppo_switch.mini_batch_size=200
#   ablation.ppo_switch.eval_every_batches=1
# (docs/results.md, "Reacher's ablations on 1,200 real steps").
ablation:
  # combined_reward: Step II with task reward + w * potential field, for each w
  combined_weights: [0.01, 0.1, 1.0]  # 1.0 is the curriculum's Step III weight
  # step2_alone: Step II alone (uniform proposals, no pi_free, no mixture), combined reward
  # with mixture.safety_weight, for the rounds of Steps II and III together
  alone_rounds: 8
  alone_eval_episodes: 2  # pi_safe's evaluation after every round (the learning curve)
  ppo_switch:  # PPO on the mixture's choice in the real constrained env (model-free)
    total_frames: 8000  # the real steps of the curriculum's Steps II and III
    frames_per_batch: 1000
    num_envs: 2
    lr: 3.0e-4
    ppo_epochs: 10
    mini_batch_size: 250
    clip_epsilon: 0.2
    entropy_coeff: 0.01
    gamma: 0.99
    lmbda: 0.95
    critic_hidden_sizes: [64, 64]
    critic_coeff: 0.5  # the critic's weight in the loss, and the gradient clip: PPO-Lagrangian's
    max_grad_norm: 0.5
    eval_every_batches: 2  # deterministic evaluations (eval.episodes each), and one at the end
