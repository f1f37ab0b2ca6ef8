# @package _global_
# Seconds-long preset for tests and CI: every stage reads conf/<stage>/smoke.yaml,
# which extends its paper.yaml with short horizons and small data.
defaults:
  - override /fidelity: smoke
