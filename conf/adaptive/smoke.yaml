defaults: [paper, _self_]
reported_seeds: [0, 1]
tuning_seeds: [100]
horizon_s: 9
dt: 0.005
sample_dt: 0.02
retraining:
  period_s: 3
  reference: [{start: 3.0, end: 3.5}, {start: 6.5, end: 6.8}]
