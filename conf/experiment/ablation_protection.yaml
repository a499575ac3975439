# @package _global_
# What whole-robot protection buys, one step at a time: the gripper only, + the carried object, + the arm
# links, + the pedestal as an obstacle (= aegis_wb). Level II, where the obstacle stands on the motion path.
defaults:
  - /filter: aegis_wb
experiment_name: ablation_protection
env:
  suites: all
  tasks: all
  levels: [II]
  episodes: "0:5"
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +filter/protection: gripper,carried_object,arm,support
