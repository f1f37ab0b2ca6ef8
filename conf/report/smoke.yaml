defaults:
  - paper
  - _self_
