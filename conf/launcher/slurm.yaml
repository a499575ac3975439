# @package _global_
# One Slurm job per multirun job, submitted as a job array by submitit.
defaults:
  - override /hydra/launcher: submitit_slurm
hydra:
  launcher:
    partition: null           # your cluster's partition (null = the cluster default)
    timeout_min: 240          # wall-clock limit per job
    cpus_per_task: 4          # set workers=<cpus_per_task> to use them for episodes
    mem_gb: 16
    gpus_per_node: 0          # 1 when the job also serves a VLA on the node
    nodes: 1
    tasks_per_node: 1
    array_parallelism: 32     # jobs of the array running at once
    constraint: null
    account: null
    qos: null
    setup: []                 # shell lines run before the job, e.g. ["source .venv/bin/activate"]
    submitit_folder: ${hydra.sweep.dir}/.submitit/%j
