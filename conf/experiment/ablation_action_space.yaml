# @package _global_
# Translational (aegis_t) vs full action space (aegis) on the whole protocol.
defaults:
  - /filter: aegis
experiment_name: ablation_action_space
env:
  suites: all
  tasks: all
  levels: all
  episodes: all
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      filter: aegis,aegis_t
