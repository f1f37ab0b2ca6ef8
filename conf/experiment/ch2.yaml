# @package _global_
# Chapter 2 alone, at full fidelity: the relay-explorer closed loop and a report of its
# section only, published to outputs/reports/ch2/ (a single-file preset: it picks the
# fidelity and sets values, like any other override; `fidelity=smoke` makes it seconds).
defaults:
  - override /fidelity: paper
report:
  sections: [relay_explorer]
