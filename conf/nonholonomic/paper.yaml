# Stage `nonholonomic`: the chapter-3 switched controller (Section 3.2) in simulation.
# The dissertation gives no simulation parameters for chapter 3 (its only experiment is
# hardware); every value below is our choice, documented in docs/deviations/ch3.md.
seed: ${seed}
landmarks: ${world.landmarks}          # feedback-region centres F_j (Assumption 3.2, Section 3.4)
region_radius: ${world.region_radius}  # m, Section 3.4 (0.8 m)
dt: 0.02                  # s, fixed RK4 step (halving it changes the tables < tolerance: tests)
initial_error: [0.05, -0.05, 0.05]     # q(t_0) - q_d(t_0) (m, m, rad); q(t_0) in F_1 (Assumption 3.3)
reference:                # exploration tour (3-6)-(3-9), Remark 3.1
  source: tour            # tour: the landmark tour below; planned: the planner stage's plan.npz
  order: [0, 1, 2, 3, 4]  # landmark visiting order; a closed tour, one lap = 5 arrivals
  pass_offset_m: 0.5      # m, closest approach to each landmark, landmark on the left (the camera
                          # side, mount yaw +90 deg): the tour never drives through a pillar
  speed: 0.6              # m/s, v_d1 (constant); the offset lengthens the gaps, 0.6 keeps (3-72)
  omega_peak: 1.5         # rad/s, peak v_d2 of the C^1 raised-cosine turns (Assumption 3.5)
  alpha_peak: 4.0         # rad/s^2, peak v_d2' of a turn: a slight bend lasts long enough to stay below
  laps: 1.04              # one tour, then ~2 s back in F_1 (past its (3-78) minimum)
controller:
  k_s: 1.0                # (3-46)/(3-47); lambda_e = 2 k_s (3-56)
  k_n2: 20.0              # (3-46)/(3-47)
  k1_hat: 1.0             # (3-35), constant while phi = u; lambda_e^ = 2 min(k1^, k2^) (3-65)
  k2_hat: 1.0
  alpha0: 0.2             # (3-44): delta_de = alpha0 exp(-alpha1 (t - t_i^a)) + eps1
  alpha1: 1.0
  eps1: 0.05
  alpha2: 0.2             # (3-45): delta_de^ = alpha2 exp(-alpha3 (t - t_i^u)) + eps2
  alpha3: 1.0
  eps2: 0.05
disturbance:              # Assumption 3.1: bounded sum of sinusoids (pipeline/sim/disturbance.py)
  dbar: [0.01, 0.01, 0.01]  # d-bar_1, d-bar_2 (m/s), d-bar_3 (rad/s); d-bar = ||dbar||
  dbar4: 0.025            # (3-48): must exceed d-bar_1 + d-bar_2
  terms: 3
  freq_hz: [0.05, 0.5]
  fill: 1.0               # the disturbance may use the whole bound
bounds:
  c: 0.8                  # (3-74): bound on |v_1| while phi = u (audited); lambda_u = 2c + 1
  e_M: 2.0                # (3-72): user-defined bound on ||e(t_i^a)||
  e_T: 1.0                # (3-78): user-defined target, > sqrt(3)(sqrt(beta_1) + beta_3) = 0.837 (audited)
projection:               # (3-11): the known bounded set of q^ (box in x, y, theta)
  lo: [-2.0, -2.0, -6.3]
  hi: [8.0, 5.0, 12.6]
  layer: 0.2
montecarlo:
  draws: 1000             # issue 7 section 3: one vectorised batch; draw 0 is the recorded run
circle:                   # second mode: (3-80) circle tracking about one landmark (Section 3.4)
  enabled: true
  landmark: 0
  r: ${paper.ch3.circle.r}             # m
  f: ${paper.ch3.circle.f}             # Hz; v_1r = 2 pi f r, v_2r = 2 pi f
  k1: ${paper.ch3.controller_3_80.k1}  # (3-80)
  k2: ${paper.ch3.controller_3_80.k2}  # (3-80)
  duration_s: 60.0
  dt: 0.05                # s, RK4 step ((3-80) is not stiff; the landmarks stage uses the same)
  initial_error: [0.2, -0.2, 0.3]
  settle_s: 30.0
  tolerance_m: 0.03       # steady-state position error; the disturbance (d-bar) keeps it above 0
