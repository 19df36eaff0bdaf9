# @package _global_
# cpo on reacher (50-step episodes): the real steps it may use to bring its cost under the limit.
env:
  task: reacher
  settings: reacher

collector:
  total_frames: 500000
