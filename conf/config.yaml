# Dwell: the single source of every parameter.
#   dwell                                   -> target=report, experiment=paper (the whole paper)
#   dwell target=<stage>                    -> that stage and whatever it consumes
#   dwell experiment=smoke                  -> the seconds-long preset (tests, CI)
#   dwell --help                            -> stages, main keys, presets
# (`dwell` is the console script; `python -m pipeline` is the same program.)
# The per-stage files conf/<stage>/<F>.yaml are chosen by `fidelity` (paper | smoke). An
# experiment preset conf/experiment/<E>.yaml picks a fidelity and may set any value, like
# the presets of lightning-hydra-template; it is merged last, so it wins over the stage files.
defaults:
  - _self_
  - paper: dissertation          # every number the dissertation reports (node `paper`)
  - world: default               # landmark / feedback-region layout shared by ch3 stages
  - fidelity: paper              # set by the experiment preset
  - optional relay_explorer: ${fidelity}
  - optional nonholonomic: ${fidelity}
  - optional planner: ${fidelity}
  - optional landmarks: ${fidelity}
  - optional localizer: ${fidelity}
  - optional vision_loop: ${fidelity}
  - optional drift_data: ${fidelity}
  - optional drift_pretrain: ${fidelity}
  - optional adaptive: ${fidelity}
  - report: ${fidelity}
  - tracking: mlflow             # mlflow | none (conf/tracking/)
  - experiment: paper
  - override hydra/help: dwell
  - override hydra/job_logging: dwell

target: report        # a stage name or a list of them
force: false          # true, or a list of stage names to recompute (their report sections too)
seed: 0               # every stage's seed interpolates this
verbose: false        # true: third-party INFO logs (Lightning, matplotlib...) too
verify: quick         # quick | full: how a store hit is checked (pipeline/store.py)
runtime:              # how a run uses the machine; never part of a cache key (pipeline/runtime.py)
  workers: 0          # parallel worker processes (rendering, training); 0: one per available CPU
  threads: 0          # torch threads per process; 0: available CPUs / workers
  device: auto        # auto (cuda where a GPU is visible) | cpu | cuda
  inference_batch: 256  # frames per localizer forward pass
sweep:                # what the multirun summary plots (pipeline.callbacks.SweepSummary)
  metrics: []         # e.g. [relay_explorer/dwell_bound_relay_s]; empty: the first metric
  x: null             # swept key on the x axis; null: the first swept key
paths:
  root: ${oc.env:DWELL_ROOT,.}      # the checkout: `dwell` sets DWELL_ROOT to it unless you do
  data: ${paths.root}/data          # the stage store
  outputs: ${paths.root}/outputs    # Hydra run dirs, mlflow.db, reports/

hydra:
  run:
    dir: ${paths.outputs}/runs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  sweep:
    dir: ${paths.outputs}/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}
  job:
    name: dwell
  callbacks:
    check_run:          # the whole run (a sweep: its top-level keys), before Hydra creates its run dir
      _target_: pipeline.callbacks.RunCheck
    run_dir:
      _target_: pipeline.callbacks.RunDirGuard
    tracking:
      _target_: pipeline.callbacks.TrackingSetup
    sweep_summary:
      _target_: pipeline.callbacks.SweepSummary
