# Seconds-long preset: a few draws, a short stretch of the tour (two regions).
defaults: [paper, _self_]
loop:
  reference:
    laps: 0.25
montecarlo:
  draws: 3
checkpoints: best     # one checkpoint per camera variant (the paper preset runs them all)
