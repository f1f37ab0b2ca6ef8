# Stage `landmarks`: the Section 3.4 experiment rendered in PyBullet (TinyRenderer).
# A camera robot circles each landmark under the (3-80) controller on the unicycle (3-1)
# with bounded disturbances (Assumption 3.1); every frame is labelled with the true pose.
seed: ${seed}
workers: 2                # parallel render processes (output identical for any count)
chunk_frames: 128         # frames per render task (fixes nothing in the output)
landmarks: ${world.landmarks}          # Section 3.4: five landmarks, one per feedback region
region_radius: ${world.region_radius}  # m, Table 3-1 experiment (0.8 m)
world_seed: 0             # textures and clutter layout
clutter: 12               # boxes / cylinders along the walls (background structure)
camera:                   # monocular camera perpendicular to the heading (Section 3.4)
  width: 96
  height: 96
  fov_deg: 60.0           # vertical field of view
  near: 0.05              # m
  far: 15.0               # m
  mount_height: 0.25      # m above the floor
  mount_yaw_deg: 90.0     # looks left: the centre of a counter-clockwise circle
trajectory:
  r: ${paper.ch3.circle.r}             # m, Section 3.4
  f: ${paper.ch3.circle.f}             # Hz, Section 3.4 (v_1r = 2 pi f r, v_2r = 2 pi f)
  k1: ${paper.ch3.controller_3_80.k1}  # (3-80)
  k2: ${paper.ch3.controller_3_80.k2}  # (3-80)
  dt: 0.05                # s, RK4 step of the closed loop
  frame_rate_hz: 10.0     # camera frames per second
  disturbance_bound: [0.03, 0.03, 0.05]  # |d_x|, |d_y| (m/s), |d_theta| (rad/s), Assumption 3.1
  initial_error: [0.03, 0.03, 0.05]      # max |q(0) - q_d(0)| per component (m, m, rad)
augment:                  # applied where a split has augment: true
  light_jitter: 0.5       # light direction perturbation (per component)
  ambient: [0.45, 0.75]   # ambient coefficient range (diffuse = 0.95 - ambient)
  gain: [0.8, 1.2]        # brightness multiplier range
  noise_std: 3.0          # grey levels: std of additive zero-mean (triangular) pixel noise
# Splits are by sequence. A sequence k of a split uses radius r + radius_offsets_m[k mod n],
# starting phase phase_offset_deg + 360 k / sequences, and its own disturbance seed.
# Test (and val) radii and phases differ from training; all radii are <= r (inside the region).
splits:
# One sequence is one lap (1 / f = 20 s): 2000 frames per landmark, 10000 in all.
  train: {sequences: 7, duration_s: 20.0, radius_offsets_m: [0.0, -0.1, -0.05], phase_offset_deg: 0.0, augment: true}
  val:   {sequences: 1, duration_s: 20.0, radius_offsets_m: [-0.025], phase_offset_deg: 30.0, augment: false}
  test:  {sequences: 2, duration_s: 20.0, radius_offsets_m: [-0.075, -0.0125], phase_offset_deg: 45.0, augment: false}
