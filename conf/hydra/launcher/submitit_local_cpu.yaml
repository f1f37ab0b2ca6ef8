# submitit's local executor (the SLURM code path without a cluster; used by the tests)
defaults:
  - submitit_local
  - _self_
timeout_min: 30
cpus_per_task: 1
gpus_per_node: 0
nodes: 1
tasks_per_node: 1
