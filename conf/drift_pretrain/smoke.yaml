defaults: [paper, _self_]
lm:
  max_epochs: 20
