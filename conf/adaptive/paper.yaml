# Stage `adaptive`: the closed loop of section 4.5 / 4.5.1, cases A, B, C x seeds, one batch.
seeds: ${.reported_seeds}               # the seeds simulated; tune.py sets ${.tuning_seeds}
reported_seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]   # Table 4-1: seed 0, mean, sd, median, failures
tuning_seeds: [100, 101, 102, 103, 104, 105, 106, 107, 108, 109]  # chose the retraining design
cases: [A, B, C]                        # Table 4-1: A (mu = 10 data), B (mu = 1 data), C (random)
mu: ${paper.ch4.system.mu}              # (4-18): the simulated system has mu = 10
g: ${paper.ch4.system.g}                # (4-19): g = diag(5, 3), so theta = [5, 3], Y = diag(u)
x0: ${paper.ch4.x0}                     # section 4.5: x(0) = [-5, 8]
theta_hat0: ${paper.ch4.theta_hat0}     # section 4.5: theta_hat(0) = [6, 6]
theta_min: 0.1                          # ours: projection floor, keeps g_hat invertible (Assumption 4.3)
radius: 5.0                             # section 4.5: x_d = [5 cos t, 5 sin t]
omega: 1.0                              #   (rad/s)
horizon_s: 100                          # Figures 4-4 to 4-9 span 100 s
dt: 0.002                               # ours: exponential-Euler step (tests/sim: convergence)
sample_dt: 0.01                         # ours: logging and retraining-data interval (100 Hz)
gains:
  k: ${paper.ch4.gains.k}               # (4-8): k = 75
  k_s: ${paper.ch4.gains.k_s}           # (4-8): k_s = 0.05
  Gamma_W: 500                          # (4-9): Gamma_W = 500 I (paper: "500 * I_13"; I_L, L = 9 here)
  Gamma_theta: ${paper.ch4.gains.Gamma_theta}   # (4-10): diag(0.1, 0.05)
retraining:
  period_s: ${paper.ch4.retraining_period_s}    # section 4.5: 25 s of data between retrainings
  # the retraining design below was chosen on tuning_seeds by pipeline.stages.adaptive.tune
  # (docs/deviations/ch4.md, "Retraining design"); the paper's settings are in brackets
  max_error: null                       # [none] the data gate: drop rows with ||e|| above this
  max_error_rate: null                  #   or ||de/dt|| above this (1/s); null: no gate (chosen)
  data: collection                      # [collection]: the rows of the collection periods only (chosen);
                                        #   all (ours): also those measured while a retraining ran
  count: 2                              # section 4.5: DNN2 and DNN3
  latency: paper                        # paper: its durations (12.4 s, 5.9 s); measured: our LM wall time
  reference: ${paper.ch4.retraining}    # section 4.5: 25 -> 37.4 s and 62.4 -> 68.3 s
  deployment:
    w_hat: model                        # ours [keep: W_hat, theta_hat continuous]: W_hat := the new network's
                                        #   output layer, theta_hat := the one its targets were formed with
    guard: slope                        # ours [none]: judge the new DNN on the rows measured since its
                                        #   retraining started: none | error | slope (pipeline/sim/adaptive.py)
  lm: ${drift_pretrain.lm}              # the same trainer and goal as pre-training (section 4.5)
evaluation:
  settle_s: 1.0                         # ours: the initial transient (e(0) = [-10, 8]) lasts < 1 s
  fail_error: 1.0                       # ours: a run fails if max ||e|| after settle_s exceeds 1
