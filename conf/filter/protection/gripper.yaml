# @package _global_
# Protection ablation step: the gripper only (the paper's protected set). Used with filter=aegis_wb (experiment=ablation_protection: +filter/protection=<this>).
variant: protection=gripper
filter:
  grounding:
    obstacle_set: identified
    carried_object: false
  fit:
    protect: [gripper]
    max_obstacles: 2            # aegis_wb's obstacle_pieces=2 per member
