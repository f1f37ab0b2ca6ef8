# Stage `landmarks`: the Section 3.4 experiment rendered in PyBullet (TinyRenderer), with
# trajectory families, appearance randomisation and held-out test conditions (issue 10;
# docs/deviations/ch3_experiment.md). Execution settings (render workers) are in `runtime`.
seed: ${seed}
landmarks: ${world.landmarks}          # Section 3.4: five landmarks, one per feedback region
region_radius: ${world.region_radius}  # m, Table 3-1 experiment (0.8 m)
world_seed: 0             # landmark patterns (the map) and clutter layout
clutter: 12               # boxes / cylinders along the walls (background structure)
wall_margin: 2.5          # m, walls beyond the outermost landmarks
frame_rate_hz: 10.0       # camera frames per second (circles; the tour's sampling)
in_view_fraction: 0.02    # a frame shows its landmark if >= 2 % of its pixels do (segmentation)
camera:                   # monocular camera perpendicular to the heading (Section 3.4)
  width: 96
  height: 96
  fov_deg: 60.0           # vertical field of view (square image: 60 deg horizontal too)
  near: 0.05              # m
  far: 15.0               # m
  mount_height: 0.25      # m above the floor
  mount_yaw_deg: 90.0     # looks left: the centre of a counter-clockwise circle
circle:                   # family `circle`: (3-1) + (3-80), Section 3.4
  f: ${paper.ch3.circle.f}             # Hz (v_1r = 2 pi f r, v_2r = 2 pi f)
  k1: ${paper.ch3.controller_3_80.k1}  # (3-80)
  k2: ${paper.ch3.controller_3_80.k2}  # (3-80)
  dt: 0.05                # s, RK4 step of the closed loop
  disturbance_bound: [0.03, 0.03, 0.05]  # |d_x|, |d_y| (m/s), |d_theta| (rad/s), Assumption 3.1
  initial_error: [0.03, 0.03, 0.05]      # max |q(0) - q_d(0)| per component (m, m, rad)
tour:                     # family `tour`: the exploration reference the `nonholonomic` stage drives
  order: ${nonholonomic.reference.order}
  speed: ${nonholonomic.reference.speed}
  omega_peak: ${nonholonomic.reference.omega_peak}
  alpha_peak: ${nonholonomic.reference.alpha_peak}
  pass_offset_m: ${nonholonomic.reference.pass_offset_m}
appearance:               # per-frame draws, uniform in [low, high] (pipeline/vision/appearance.py)
  reference: {}           # no randomisation: default light, decor 0 (what the closed loop may use)
  train:                  # training (and val, iid, held-out-trajectory, tour) frames
    light_jitter: 0.5     # light direction perturbation per component
    ambient: [0.4, 0.75]
    diffuse: [0.2, 0.5]
    colour_shift: [0.0, 0.12]   # |c|: red gain e^c, blue gain e^-c (colour temperature), random sign
    exposure: [0.8, 1.25]
    noise_std: [0.0, 4.0]       # grey levels, zero-mean sensor noise
    blur_prob: 0.25
    blur_px: [2, 4]             # horizontal motion blur (px)
    occluder_prob: 0.15
    occluder_size: [0.05, 0.15]
    decor_seeds: [0, 1, 2, 3, 4, 6, 8, 9, 10, 11]  # wall/floor/clutter textures (landmarks never change):
                                # ten, chosen on val (was 0-2); 5 and 7 are the unseen looks below
  shifted:                # validation only: outside the training ranges, between them and `held_out`
    light_jitter: 0.7     # where ranges meet (ends shared), and its own unseen decor (docs/deviations)
    ambient: [0.35, 0.4]
    diffuse: [0.2, 0.5]
    colour_shift: [0.12, 0.18]
    exposure: [0.75, 0.8]
    noise_std: [4.0, 5.0]
    blur_prob: 0.25
    blur_px: [2, 4]
    occluder_prob: 0.15
    occluder_size: [0.05, 0.15]
    decor_seeds: [5]
  held_out:               # outside every training range, and an unseen decor
    light_jitter: 0.9
    ambient: [0.22, 0.35]       # dim
    diffuse: [0.15, 0.3]
    colour_shift: [0.18, 0.3]   # stronger white-balance error
    exposure: [0.6, 0.75]
    noise_std: [5.0, 8.0]
    blur_prob: 0.25
    blur_px: [2, 4]
    occluder_prob: 0.15
    occluder_size: [0.05, 0.15]
    decor_seeds: [7]
# Sets: per landmark, `sequences` x `frames` (schema.SetConfig). Splits by sequence and seed;
# val: the training appearance, plus `shifted_appearance` (tunes augmentation for robustness);
# test conditions: iid (held-out sequences of the training families and appearance),
# held_out_trajectory (families never trained on), held_out_appearance, tour.
# `free` bearing 40 deg: past the 30 deg half field of view, so the landmark cut by the image
# border (kept while >= in_view_fraction shows) is in training, as passes and the tour see it.
sets:
  train_circle: {split: train, family: circle, sequences: 10, frames: 200, distance_m: [0.4, 1.0]}
  train_free:   {split: train, family: free, sequences: 10, frames: 200, distance_m: [0.35, 0.9], bearing_deg: 40.0}
  val_circle:   {split: val, family: circle, sequences: 1, frames: 200, distance_m: [0.4, 1.0]}
  val_free:     {split: val, family: free, sequences: 1, frames: 200, distance_m: [0.35, 0.9], bearing_deg: 40.0}
  val_shifted_circle: {split: val, condition: shifted_appearance, appearance: shifted, family: circle, sequences: 1, frames: 100, distance_m: [0.4, 1.0]}
  val_shifted_free:   {split: val, condition: shifted_appearance, appearance: shifted, family: free, sequences: 1, frames: 100, distance_m: [0.35, 0.9], bearing_deg: 40.0}
  iid_circle:   {split: test, condition: iid, family: circle, sequences: 2, frames: 200, distance_m: [0.4, 1.0]}
  iid_free:     {split: test, condition: iid, family: free, sequences: 1, frames: 200, distance_m: [0.35, 0.9], bearing_deg: 40.0}
  pass:         {split: test, condition: held_out_trajectory, family: pass, sequences: 20, frames: 40, distance_m: [0.35, 0.75], reach_m: 0.9, curvature: [-0.5, 0.5]}
  approach:     {split: test, condition: held_out_trajectory, family: approach, sequences: 20, frames: 30, distance_m: [0.35, 0.75], reach_m: 1.3, curvature: [-0.5, 0.5]}
  appearance_circle: {split: test, condition: held_out_appearance, appearance: held_out, family: circle, sequences: 1, frames: 200, distance_m: [0.4, 1.0]}
  appearance_free:   {split: test, condition: held_out_appearance, appearance: held_out, family: free, sequences: 1, frames: 200, distance_m: [0.35, 0.9], bearing_deg: 40.0}
  tour:                   # the tour's frames within the feedback regions, jittered by a tracking error
    split: test
    condition: tour
    family: tour
    sequences: 10
    reach_m: ${world.region_radius}
    jitter: [0.05, 0.05, 0.05]   # m, m, rad
