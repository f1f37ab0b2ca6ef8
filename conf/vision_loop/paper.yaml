# Stage `vision_loop`: the chapter-3 switched loop closed by the camera localizer (the
# dissertation's future work, Chapter 5). The loop (controller, tour, bounds) is the
# `nonholonomic` stage's, interpolated field by field; choices in docs/deviations/ch3.md.
seed: ${seed}
loop:
  seed: ${nonholonomic.seed}
  landmarks: ${nonholonomic.landmarks}
  region_radius: ${nonholonomic.region_radius}
  dt: ${nonholonomic.dt}
  initial_error: ${nonholonomic.initial_error}
  reference:                # field by field, so a preset may shorten the run (laps)
    source: ${nonholonomic.reference.source}
    order: ${nonholonomic.reference.order}
    pass_offset_m: ${nonholonomic.reference.pass_offset_m}
    speed: ${nonholonomic.reference.speed}
    omega_peak: ${nonholonomic.reference.omega_peak}
    alpha_peak: ${nonholonomic.reference.alpha_peak}
    laps: ${nonholonomic.reference.laps}
  controller: ${nonholonomic.controller}
  disturbance: ${nonholonomic.disturbance}
  bounds: ${nonholonomic.bounds}
  projection: ${nonholonomic.projection}
world_landmarks: ${landmarks.landmarks}     # the rendered world must be the loop's
measurement_rate_hz: 10.0                   # Section 3.4's camera runs at about 10 Hz
camera_rate_hz: ${landmarks.frame_rate_hz}   # a measurement needs a frame
variants: [truth, atloc, posenet, noisy_truth]
estimators: [reset, filtered]
checkpoints: all             # every seed of each camera variant, with their mean and spread (or: best,
                             # the lowest validation error per variant)
noise_variant: atloc         # noisy_truth: the true pose plus atloc's tour-condition errors
appearance: tour             # frames drawn with the tour condition's appearance model
confidence_gate: true        # no measurement when the localizer's landmark confidence is below the
                             # threshold calibrated on val (localizer checkpoints.json; deviations)
filter:
  gate: 3.0                  # reject a measurement whose innovation exceeds 3 standard deviations
  r_scale: 1.0               # measurement std = the localizer's robust tour error spread
montecarlo:
  draws: 100                 # the same disturbance draws for every combination
