# @package _global_
# Full fidelity: every stage reads conf/<stage>/paper.yaml (the paper's parameters).
