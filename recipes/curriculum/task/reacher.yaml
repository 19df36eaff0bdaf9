# @package _global_
# Reacher + bar (thesis section 4.3.1): 50-step episodes, a 2-link arm whose fingertip must
# not cross the bar. `make run` is this job (12-23 min per seed here, with other jobs running).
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

# Steps II and III spend 600 real steps each (3 rounds of 200, four episodes): CPO needed
# 10,000-30,000 to bring its cost under the limit, and the thesis' point is that the curriculum
# needs a small share of that (issue 10's target: at most 10 %; 1,200 is 5.6 % of CPO's mean).
# The labels the rounds no longer collect come from the learned model. Over 5 seeds: 0
# violations in training and in 2,000 evaluation steps of each policy, normalised 0.84-0.92;
# with 4 rounds of 1,000 each it was 0 violations too, 0.80-0.95 (docs/results.md, "This round")
safeguard:  # Step II: DAgger rounds into pi_safe
  rounds: 3
  steps_per_round: 200
  imagined_states: 1000  # per round: states pi_safe reaches in the learned model, labelled by the expert

mixture:  # Step III: the ChoicePlanner over choice sequences
  rounds: 3
  steps_per_round: 200
  num_candidates: 64
  horizon: 10
  prior_states: ${collector.total_frames}  # every Step I state, its choice labelled by the model
  # pi_safe fine-tuned on imagined handovers from pi_free: with the small budget, seed 1's
  # mixture alone violated on 8 of 500 steps, every time with pi_safe in control
  handover_states: 2000
  handover_horizon: 20
  handover_rounds: 2
  shield_fallback: planner  # the shielded evaluation checks pi_safe's actions too

eval:
  episodes: 40  # 2,000 steps per evaluated policy: the target is at most 1 violating step in 1,000
