# @package _global_
# Local parallel multirun: one joblib (loky) process per job.
defaults:
  - override /hydra/launcher: joblib
hydra:
  launcher:
    n_jobs: 2           # jobs at once; -1 = one per core
    backend: loky
    prefer: processes
