# @package _global_
# Protection ablation step: + the carried object. Used with filter=aegis_wb (experiment=ablation_protection: +filter/protection=<this>).
variant: protection=carried_object
filter:
  grounding:
    obstacle_set: identified
    carried_object: true
  fit:
    protect: [gripper, carried_object]
    max_obstacles: 2            # aegis_wb's obstacle_pieces=2 per member
