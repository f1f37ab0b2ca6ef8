defaults: [paper, _self_]
horizon_s: 60
sample_dt: 0.1
freq_hz: [0.05, 0.3]
