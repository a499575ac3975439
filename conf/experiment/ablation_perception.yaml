# @package _global_
# Ablation of perception (identify x ground). vlm_* need a VLM endpoint, *_gdino torch + weights.
defaults:
  - /filter: aegis
experiment_name: ablation_perception
env:
  suites: all
  tasks: all
  levels: [II]
  episodes: "0:10"
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      perception: oracle_seg,oracle_gdino,vlm_seg,vlm_gdino
