# Stage `drift_data`: pre-training data for chapter 4 (section 4.5, 4.5.1).
seeds: ${adaptive.seeds}                      # one data set per seed of the adaptive stage
horizon_s: ${paper.ch4.pretraining_sim_s}   # section 4.5: a 600 s simulation per data set
mu:                                         # (4-18): case A data from the simulated system,
  A: ${paper.ch4.system.mu}                 #   mu = 10 (section 4.5)
  B: ${paper.ch4.system.mu_transfer}        #   case B (transfer learning) from mu = 1 (4.5.1)
sample_dt: 0.05        # ours (paper silent): 20 Hz samples, 12001 (x, f) pairs per run
amplitude: 8.0         # ours: |x_i| <= 8 covers the circle |x_d| = 5 and x(0) = [-5, 8]
terms: 3               # ours: sinusoids per state component
freq_hz: [0.01, 0.1]   # ours: slow enough to sweep the square, fast enough to revisit it
