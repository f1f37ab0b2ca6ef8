# Stage `planner`: dwell-time-aware exploration tours (docs/deviations/ch3_planner.md).
# The dissertation names this as future work (chapter 5) and gives no numbers: every value
# below is ours. The loop (gains, disturbance bound, e_M, e_T, c, dt, regions, initial
# error, the hand-built tour) is the nonholonomic stage's, interpolated whole.
seed: ${seed}
area: [[-1.5, -1.5], [7.5, -1.5], [7.5, 4.1], [-1.5, 4.1]]   # m, exploration area (inside loop.projection)
obstacles:                      # m, polygons; clear of the landmarks and of the hand-built tour
  - [[2.6, 1.0], [3.4, 1.0], [3.4, 1.6], [2.6, 1.6]]
  - [[1.2, -1.3], [1.8, -1.3], [1.8, -0.8], [1.2, -0.8]]
start_region: 0                 # tours start in F_1, like the hand-built tour (Assumption 3.3)
sensor:                         # footprint coverage is measured with, for every tour (the hand-built one too)
  model: camera                 # disc | camera: the chapter-3 camera's floor footprint (docs/deviations/ch3_planner.md)
  radius_m: 0.5                 # m, disc about the vehicle
  range_m: 1.5                  # m, camera: farthest floor point counted as seen (ours; its straight swath ~ the disc's)
  fov_deg: ${landmarks.camera.fov_deg}          # the chapter-3 camera (Section 3.4, conf/landmarks)
  width: ${landmarks.camera.width}
  height: ${landmarks.camera.height}
  mount_height: ${landmarks.camera.mount_height}
  mount_yaw_deg: ${landmarks.camera.mount_yaw_deg}
limits:
  speed: ${nonholonomic.reference.speed}  # m/s, v_d1: the hand-built tour's; |v_1| < c = 0.8 of (3-74) while phi = u (audited)
  omega_max: 1.5                # rad/s, |v_d2| inside the regions; the hand-built tour's omega_peak
  omega_u: 0.7                  # rad/s, |v_d2| on excursions: turning late in one, where delta_d^ (3-45) is small, drives |v_1| above c
  smoothing_s: 0.7              # s, Hann smoothing of v_d2 (Assumption 3.5: v_d' bounded); moves the path < smoothing_m
margins:
  tracking_m: 0.1               # m, regions shrunk / obstacles grown by the tracking error allowance
  smoothing_m: 0.06             # m, the planned path keeps tracking_m + this; smoothing moves it less (audited)
  time_s: 0.1                   # s, slack on every (3-72) and (3-78) condition
  loiter_inset_m: 0.1           # m
search:
  sample_m: 0.05                # m, pose spacing and coverage raster
  stations: 12                  # entry/exit poses per region
  offsets_deg: [-35.0, 0.0, 35.0]
  loiter_angles: 16
  via_points: 8                 # interior poses of pass-through visits (centre + a ring of 8)
  viewpoint_spacing_m: 0.3
  headings: 8
  shortlist: 48
  # the coverage planner plans at every level d-bar = (s, s, s) of an absolute ladder from the
  # first that bounds the loop's d-bar, and keeps the best that passes the loop's (3-72)/(3-78):
  # coverage then cannot rise with d-bar (docs/deviations/ch3_planner.md, "Monotone in d-bar")
  ladder_floor: 0.0025          # levels s = ladder_floor 2^(k / ladder_per_doubling), k = 0, 1, ...
  ladder_per_doubling: 8        # (0.01 is a level: the loop's default d-bar)
ompl:
  rrt_iterations: 200           # RRT* iterations per obstacle detour (an iteration budget: deterministic)
  resolution_m: 0.02
calibration:                    # 0 draws: the planner's predictions are the chapter's bounds alone
  draws: 0                      # > 0: scale them by observed/predicted on tuning draws of the tour
  seed: 1000                    # tuning seed, disjoint from the reported loop.seed
  safety: 0.25
draws: 200                      # Monte Carlo draws per tour (the nonholonomic stage's draws 0..199)
coverage_points: 60
loop: ${nonholonomic}
