# Seconds-long preset: coarser search, fewer draws (same world, same time budget).
defaults: [paper, _self_]
search:
  sample_m: 0.1
  stations: 8
  offsets_deg: [-30.0, 30.0]
  loiter_angles: 8
  viewpoint_spacing_m: 0.6
  headings: 4
  shortlist: 8
ompl:
  rrt_iterations: 60
  resolution_m: 0.05
draws: 20
coverage_points: 20
