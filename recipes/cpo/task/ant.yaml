# @package _global_
# cpo on ant (500-step episodes): the real steps it may use to bring its cost under the limit.
env:
  task: ant
  settings: ant

collector:
  total_frames: 1000000
