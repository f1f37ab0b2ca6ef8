# Stage `relay_explorer`: the chapter-2 relay-explorer simulation (Section 2.4).
# Table 2-1 values interpolate the dissertation's numbers (conf/paper/dissertation.yaml);
# the values the paper omits are our choices, each documented in docs/deviations/ch2.md.
seed: ${seed}
dt: 0.01                  # s, fixed forward-Euler step (halving it: events < 0.05 s, maxima < 5 %; tests)
horizon_s: ${paper.ch2.horizon_s}   # s, Figure 2-3 (t = 0 .. 64 s)
plant_drift: estimate     # estimate: x_0' = f_e(x^_0) + v_0 + d_0 | literal: x_0' = f_e(x_0) + v_0 + d_0 (2-2)

# --- relay agent: (2-1), (2-13), (2-14), (2-56), (2-57), Table 2-1 ---
v_r_max: ${paper.ch2.relay.v_r_max}        # m/s, (2-56)/(2-57)
R_com: ${paper.ch2.relay.R_com}            # m, Assumption 2.4
k_r: ${paper.ch2.relay.k_r}                # (2-13)
k_r_hat: ${paper.ch2.relay.k_r_hat}        # (2-14); lambda_r_hat = 2 k_r_hat (2-28)
d_r_bar: ${paper.ch2.relay.d_r_bar}        # m/s, Assumption 2.2 and the sgn gain of (2-13)
e_M_r: ${paper.ch2.relay.e_M_r}            # m, (2-31)/(2-35)
e_hat_M_r: ${paper.ch2.relay.e_hat_M_r}    # m, Theorem 2.2
e_tilde_M_r: ${paper.ch2.relay.e_tilde_M_r}  # m, Section 2.3.1, Remark 2.2
region:                                     # feedback region F (Section 2.4.1); x_goal of (2-57) = center
  center: ${paper.ch2.relay.feedback_region.center}
  radius: ${paper.ch2.relay.feedback_region.radius}
# CALIBRATED, not from the paper: k_vrd, turn_radius and x_r_init were chosen on the
# `calibration` grid below to minimise the event-time MAE against Figure 2-3 (deviations ch2.md 7)
k_vrd: 2.0                # (2-56)/(2-57) gain, omitted by the paper; calibrated
turn_radius: 0.8          # m, the relay "reaches" the leader and turns back (Section 2.4), <= R_com; calibrated
x_r_init: [5.3, -5.3]     # m, x_r(t_0) in F (Assumption 2.6); calibrated, 0.28 m from the centre toward the leader
c_r: 0.0                  # Lipschitz constant of f_r = 0 (Section 2.4), lambda_r_tilde = 2 c_r + 1 (2-31)

# --- explorer agents: (2-2), (2-11), (2-17), (2-19), Table 2-1 ---
v_e_max: ${paper.ch2.explorers.v_e_max}        # m/s, Table 2-1 (audited, Assumption 2.7)
k_e0_hat: ${paper.ch2.explorers.k_e0_hat}      # (2-17)
k_ef_hat: ${paper.ch2.explorers.k_ef_hat}      # (2-19)
e_hat_M_e: ${paper.ch2.explorers.e_hat_M_e}    # m, Theorem 2.4
e_tilde_M_e: ${paper.ch2.explorers.e_tilde_M_e}  # m, Theorem 2.5
e_tilde_m_e: ${paper.ch2.explorers.e_tilde_m_e}  # m, Theorem 2.5
p1: ${paper.ch2.explorers.p1}                  # m, leader body frame (Section 2.4)
p2: ${paper.ch2.explorers.p2}
a: ${paper.ch2.explorers.desired_circle.a}          # m, x_0d radius (Section 2.4)
omega: ${paper.ch2.explorers.desired_circle.omega}  # rad/s
adjacency: [[0.0, 1.0], [1.0, 0.0]]   # follower graph (Section 1.3.2, Assumption 2.1); ours: the two followers linked
follower_reset: true      # at a service x^_i <- x^_0 + (x_i - x_0); ours (the paper only says "updated")
d_0_bar: 0.002            # m/s, leader disturbance bound (Assumption 2.2); omitted, ours = 2 d_r_bar
d_f_bar: 0.002            # m/s, follower disturbance bound; omitted, ours = d_0_bar
c_e: 2.2                  # Lipschitz constant of x^2 on |x| <= a + e_hat_M_e + margin (2-42); ours
c_1: 0.0                  # MVT constant of N~ (2-21): 0, the followers of Section 2.4 have no drift

disturbance:              # Assumption 2.2: bounded sum of sinusoids (pipeline/sim/disturbance.py)
  terms: 3
  freq_hz: [0.005, 0.05]  # Hz: periods 20-200 s, drift-like over a 15 s loss of feedback
  fill: 1.0               # the disturbance may use the whole bound d_bar

montecarlo:               # issue 7 section 3: N seeded disturbance draws in one vectorised batch
  draws: 1000

calibration:              # the grid of the three calibrated values (table ch2_calibration: one at a time;
                          # python -m pipeline.stages.relay_explorer.calibrate: every combination)
  k_vrd: [1.0, 1.5, 2.0, 3.0, 4.0, 8.0]
  turn_radius: [0.4, 0.6, 0.8, 1.0, 1.2, 1.5]   # m, <= R_com
  x_r_init: [[5.5, -5.5], [5.3, -5.3], [5.15, -5.15], [5.0, -5.0], [4.8, -4.8], [4.5, -4.5]]  # m, in F
  search_draws: 2         # tuning disturbance draws per grid point (stream 2: not the reported runs)
