# Seconds-long preset: a shorter exact shortlist and fewer draws (same world, same time budget).
defaults: [paper, _self_]
search:
  shortlist: 12
  ladder_per_doubling: 1         # levels 0.0025, 0.005, 0.01, 0.02, ...: two plans at the loop's d-bar
ompl:
  rrt_iterations: 100
draws: 20
coverage_points: 20
sensor:
  model: disc   # the cheaper footprint for seconds-long runs; a test covers the camera's 2x goal
