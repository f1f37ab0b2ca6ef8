# Seconds-long localizer for tests and CI: a tiny encoder, a few epochs.
defaults: [paper, _self_]
model:
  widths: [8, 16, 32]
  feat_dim: 32
max_epochs: 3
patience: 3
batch_size: 32
workers: 1                     # in-process: spawning workers costs more than the training
