defaults: [paper, _self_]
# seconds: a few short sequences at a small resolution
camera: {width: 32, height: 32}
splits:
  train: {sequences: 2, duration_s: 2.0}
  val:   {sequences: 1, duration_s: 1.0}
  test:  {sequences: 1, duration_s: 1.0}
