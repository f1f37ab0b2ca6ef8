defaults: [paper, _self_]
# seconds: a few short sequences at a small resolution
camera: {width: 32, height: 32}
sets:
  train_circle: {sequences: 2, frames: 15}
  train_free: {sequences: 1, frames: 20}
  val_circle: {frames: 8}
  val_free: {frames: 8}
  val_shifted_circle: {frames: 8}
  val_shifted_free: {frames: 8}
  iid_circle: {sequences: 1, frames: 8}
  iid_free: {frames: 8}
  pass: {sequences: 2, frames: 8}
  approach: {sequences: 2, frames: 6}
  appearance_circle: {frames: 8}
  appearance_free: {frames: 8}
  tour: {sequences: 1}
