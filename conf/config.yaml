# Dwell: the single source of every parameter.
#   python -m pipeline                      -> target=report, experiment=paper (the whole paper)
#   python -m pipeline target=<stage>       -> that stage and whatever it consumes
#   python -m pipeline experiment=smoke     -> the seconds-long preset (tests, CI)
# An experiment preset named E is the set of files conf/<stage>/E.yaml.
defaults:
  - paper: dissertation          # every number the dissertation reports (node `paper`)
  - world: default               # landmark / feedback-region layout shared by ch3 stages
  - experiment: paper
  - optional relay_explorer: ${experiment}
  - optional nonholonomic: ${experiment}
  - optional landmarks: ${experiment}
  - optional localizer: ${experiment}
  - optional drift_data: ${experiment}
  - optional drift_pretrain: ${experiment}
  - optional adaptive: ${experiment}
  - report: ${experiment}
  - _self_

target: report        # a stage name or a list of them
force: false          # true, or a list of stage names to recompute
seed: 0               # every stage's seed interpolates this
tracking: mlflow      # mlflow | none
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
  data: data          # the stage store
  outputs: outputs    # Hydra run dirs, mlflow.db, reports/

hydra:
  run:
    dir: ${paths.outputs}/runs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  sweep:
    dir: ${paths.outputs}/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}
  callbacks:
    check_run_config:   # paths and top-level keys, before Hydra creates its run dir
      _target_: pipeline.config.check_run_config
    tracking:
      _target_: pipeline.callbacks.TrackingSetup
    sweep_summary:
      _target_: pipeline.callbacks.SweepSummary
