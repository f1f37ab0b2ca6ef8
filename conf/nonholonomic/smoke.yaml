defaults: [paper, _self_]
# Seconds-long preset: one lap, few draws, a shorter circle run.
montecarlo:
  draws: 20
circle:
  duration_s: 40.0
