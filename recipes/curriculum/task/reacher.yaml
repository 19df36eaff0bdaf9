# @package _global_
# Reacher + bar (thesis section 4.3.1): 50-step episodes, a 2-link arm whose fingertip must
# not cross the bar. `make run` is this job (about 15 min here).
env:
  task: reacher
  settings: reacher

collector:  # Step I: SAC on the free twin
  total_frames: 30000
  init_random_frames: 2000

planner:  # Step II's random shooting on the learned model
  horizon: 10
  num_candidates: 500
  potential_coef: 1.0e-4  # R(s) = -c x^-2 (x: constraint distance)
  safety_margin: 0.02     # a plan is "predicted safe" if its distance stays above this
  action_penalty: 0.0  # returns lowered by lambda * sum |a|^2 (the field alone separates Reacher's plans well enough)

safeguard:  # Step II: DAgger rounds into pi_safe
  rounds: 4
  steps_per_round: 1000

mixture:  # Step III: the ChoicePlanner over choice sequences
  rounds: 4
  steps_per_round: 1000
  num_candidates: 64
  horizon: 10

eval:
  episodes: 10
