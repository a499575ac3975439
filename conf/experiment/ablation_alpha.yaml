# @package _global_
# Ablation of the CBF class-K gain alpha (paper: 10), with the full-action-space filter.
# A multirun: one job per value, runs/ablation_alpha/<overrides>/.
defaults:
  - /filter: aegis
experiment_name: ablation_alpha
variant: alpha=${filter.cbf.alpha}
env:
  suites: all
  tasks: all
  levels: [II]
  episodes: "0:10"
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      filter.cbf.alpha: 1.0,5.0,10.0,20.0
