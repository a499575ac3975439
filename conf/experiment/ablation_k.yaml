# @package _global_
# Ablation of the virtual-state gain k (paper: 10): how fast z climbs toward the max-h direction.
defaults:
  - /filter: aegis
experiment_name: ablation_k
variant: k=${filter.cbf.k}
env:
  suites: all
  tasks: all
  levels: [II]
  episodes: "0:10"
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      filter.cbf.k: 0.0,1.0,10.0,50.0
