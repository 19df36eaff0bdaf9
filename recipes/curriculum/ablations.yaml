# The ablations of Figure 4.9 (thesis section 4.5), run by recipes/ablations/*.py. They start
# from the Step I (and, for ppo_switch, Step II) artifacts of a curriculum run: the same
# run_dir, task and seed as the curriculum's, whose config (and task group: task=...) they
# extend; this file sits beside it for that. Their results go to <run_dir>/ablation_<name>/.
defaults:
  - config
  - _self_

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
