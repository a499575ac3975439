# @package _global_
# Protection ablation step: + the forearm and wrist links. Used with filter=aegis_wb (experiment=ablation_protection: +filter/protection=<this>).
variant: protection=arm
filter:
  grounding:
    obstacle_set: identified
    carried_object: true
  fit:
    protect: [gripper, carried_object, arm]
    max_obstacles: 2            # aegis_wb's obstacle_pieces=2 per member
