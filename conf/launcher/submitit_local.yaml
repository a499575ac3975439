# @package _global_
# submitit on this machine (the same code path as Slurm, for testing job arrays locally).
defaults:
  - override /hydra/launcher: submitit_local
hydra:
  launcher:
    timeout_min: 60
    cpus_per_task: 1
    gpus_per_node: 0
    mem_gb: 4
    nodes: 1
    tasks_per_node: 1
    submitit_folder: ${hydra.sweep.dir}/.submitit/%j
