# Seconds-long preset: the paper parameters on a shorter horizon with a coarser step.
defaults:
  - paper
  - _self_

dt: 0.02
horizon_s: 30.0
montecarlo:
  draws: 20
