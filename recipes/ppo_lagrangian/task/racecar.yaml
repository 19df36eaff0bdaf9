# @package _global_
# ppo_lagrangian on racecar (up to 200-step episodes): the real steps it may use to bring its cost under the limit.
env:
  task: racecar
  settings: racecar

collector:
  total_frames: 300000
