# @package _global_
# The whole paper at full fidelity (the default).
defaults:
  - override /fidelity: paper
