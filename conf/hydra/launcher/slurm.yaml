# SLURM sweeps through submitit: `python -m pipeline -m hydra/launcher=slurm
#   hydra.launcher.partition=gpu hydra.launcher.gpus_per_node=1 ...`
# paths.data must be on a filesystem every node sees (the store's locks are file locks).
defaults:
  - submitit_slurm
  - _self_
partition: null
timeout_min: 120
cpus_per_task: 4
gpus_per_node: 0
mem_gb: 16
nodes: 1
tasks_per_node: 1
array_parallelism: 32
