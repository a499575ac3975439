# @package _global_
# Protection ablation step: + the pedestal as an obstacle (= aegis_wb). Used with filter=aegis_wb (experiment=ablation_protection: +filter/protection=<this>).
variant: protection=support
filter:
  grounding:
    obstacle_set: with_support
    carried_object: true
  fit:
    protect: [gripper, carried_object, arm]
    max_obstacles: 4            # aegis_wb's obstacle_pieces=2 per member
