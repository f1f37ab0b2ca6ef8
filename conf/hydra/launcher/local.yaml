# Local parallel sweeps: `python -m pipeline -m hydra/launcher=local hydra.launcher.n_jobs=2 ...`
# Jobs share the stage store; a key several jobs need is computed once (file lock).
defaults:
  - joblib
  - _self_
n_jobs: 2
backend: loky
