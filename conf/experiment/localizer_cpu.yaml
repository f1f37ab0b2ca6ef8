# @package _global_
# The camera experiment (stages landmarks + localizer) and the vision loop, sized for a
# shared 2-core CPU session: the paper preset in everything (its rendered dataset, so the
# `landmarks` entry is shared with `experiment=paper`; model, variants, seeds, test
# conditions) except the training length: 3 epochs instead of 15 (the cosine schedule
# still decays to 0 over them). Report: the ch. 3 camera sections.
defaults:
  - override /fidelity: paper
localizer:
  max_epochs: 3
report:
  sections: [landmarks, localizer, vision_loop]
