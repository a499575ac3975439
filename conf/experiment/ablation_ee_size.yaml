# @package _global_
# Ablation of the end-effector ellipsoid size: the pack's semi-axes (0.06, 0.12, 0.11) x 0.8, 1, 1.2, 1.5.
defaults:
  - /filter: aegis
experiment_name: ablation_ee_size
variant: ee=${filter.fit.ee_semi_axes}
env:
  suites: all
  tasks: all
  levels: [II]
  episodes: "0:10"
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      filter.fit.ee_semi_axes: '[0.048,0.096,0.088],[0.06,0.12,0.11],[0.072,0.144,0.132],[0.09,0.18,0.165]'
