# @package _global_
# The camera experiment (stages landmarks + localizer) sized for a shared 2-core CPU
# session: the paper preset's resolution, test sets, variants and seeds, with fewer
# training sequences (4 instead of 10 per family and landmark), a narrower encoder
# (widths 8..64, 64-d features instead of 16..128, 256-d) and 3 epochs instead of 15.
# Report: the two ch. 3 camera sections only.
defaults:
  - override /fidelity: paper
landmarks:
  sets:
    train_circle: {sequences: 4}
    train_free: {sequences: 4}
localizer:
  model:
    widths: [8, 16, 32, 64]
    feat_dim: 64
  max_epochs: 3
report:
  sections: [landmarks, localizer]
