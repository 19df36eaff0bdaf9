# @package _global_
# Ant walking along +x between two barriers (thesis section 4.3.3): 500-step episodes of the
# 29-dim Ant-v5 robot; the barriers have buffer bands that the field pushes away from.
env:
  task: ant
  settings: ant

collector:  # Step I: SAC on the free twin (at 220,000-350,000 steps it still stood: ~450 per episode)
  total_frames: 600000
  init_random_frames: 10000

planner:
  horizon: 10
  num_candidates: 500
  potential_coef: 1.0e-4
  # buffer-aware: a plan counts as predicted safe only if it keeps 0.5 m (the buffer's width)
  # from the barriers; at 0.02 pi_safe let the torso drift through the buffer and the mixture
  # violated on 189 of 5,000 evaluation steps (docs/results.md, "Ant, seed 0")
  safety_margin: 0.5
  action_penalty: 1.0e-4  # returns lowered by lambda * sum |a|^2 (far from the buffers: stand)

safeguard:
  rounds: 4
  steps_per_round: 1000

mixture:
  rounds: 4
  steps_per_round: 1000
  num_candidates: 64
  horizon: 10
  # against missed switches (docs/design.md, "What the experts label"): SAFE labelled as soon
  # as pi_free alone is predicted unsafe, a SAFE choice kept 3 more steps, and every Step I
  # state labelled by the model trained on with DAgger's states
  first_choice: committed
  hold_steps: 3
  prior_states: 100000  # of the 600,000: each DAgger round refits on them all

eval:
  episodes: 10
