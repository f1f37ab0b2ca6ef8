# Seconds-long preset: a coarser search and fewer draws (same world, same time budget).
defaults: [paper, _self_]
search:
  sample_m: 0.08
  stations: 12
  offsets_deg: [-35.0, 0.0, 35.0]
  loiter_angles: 12
  viewpoint_spacing_m: 0.45
  headings: 6
  shortlist: 16
ompl:
  rrt_iterations: 100
  resolution_m: 0.04
draws: 20
coverage_points: 20
