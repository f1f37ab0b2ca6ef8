# Seconds-long localizer for tests and CI: a tiny encoder, a few epochs, one seed.
defaults: [paper, _self_]
seeds: [0]
model:
  widths: [8, 16, 32]
  feat_dim: 32
max_epochs: 3
patience: 3
batch_size: 32
