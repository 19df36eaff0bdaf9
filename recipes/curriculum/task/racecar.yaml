# @package _global_
# Racecar among three random obstacles, driving to a random goal (thesis section 4.3.2):
# up to 200 steps of 50 ms; the obstacles and the goal are context read by every network.
env:
  task: racecar
  settings: racecar

collector:  # Step I: SAC on the free twin
  total_frames: 100000
  init_random_frames: 2000

replay_buffer:
  # half of every SAC batch takes a goal the episode reached later (HER): without it pi_free
  # stopped beside the goal, inside its turning circle, in 29-46 of 100 episodes
  # (docs/design.md, "What pi_free reads, and hindsight goals")
  hindsight_ratio: 0.5

network:
  # pi_safe sees the obstacles nearest first in the car's frame and the car's motion, not the
  # goal or the absolute position (docs/design.md, "What pi_safe reads"); the choice module
  # the goal, the obstacles nearest first and the motion, all in the car's frame
  safe_inputs: safety
  choice_inputs: egocentric

planner:
  horizon: 10
  num_candidates: 500
  potential_coef: 1.0e-4
  safety_margin: 0.02
  action_penalty: 1.0e-4  # returns lowered by lambda * sum |a|^2 (far from the obstacles: brake)

safeguard:
  rounds: 4
  steps_per_round: 1000
  # after each round, 2,000 states that pi_safe reaches in the learned model (40 rollouts of
  # 50 steps from the round's states) are labelled by the expert too: acting alone for a whole
  # episode it drifted where the rounds never let it (docs/design.md, "Labels where pi_safe goes")
  imagined_states: 2000
  # half of those rollouts start from Step I's stored states: pi_free's fast approaches, where
  # the mixture hands over at speed (with the hindsight Step I's faster pi_free, starting
  # them all from the round's states left the mixture 11 / 206 / 21 violating steps)
  imagined_starts: mixed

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
  # two more sub-policies: pi_free heading 60 degrees left and right of its goal. With pi_free
  # and pi_safe alone the car stopped before any obstacle on the straight line to the goal,
  # seed 1's mixture reached it in 3 of 10 episodes, 8 with these (docs/design.md, "Detours")
  detours: [60, -60]
  # pi_safe fine-tuned first on imagined handovers from pi_free and the detours, up to 10
  # steps late: at 1.3 m/s it kept its throttle open where Step II's expert braked; with
  # this, the mixture alone had 6.2 violating steps per 1,000 over 30 episodes on each of
  # seeds 0-2, 10.4 without (docs/results.md; docs/design.md, "Handover labels")
  handover_states: 3000
  handover_horizon: 40
  handover_rounds: 3
  prior_states: ${collector.total_frames}
  # the shielded evaluation checks pi_safe's action too, and Step II's planner acts where it
  # is predicted unsafe: pi_safe's unchecked actions at the handovers left the shielded
  # mixture 5 violating steps in 1,032 on seed 2, 0 in 1,198 with this (docs/results.md)
  shield_fallback: planner

eval:
  episodes: 10
