# AEGIS, whole robot (docs/design.md, "Whole-robot protection"): full action space; the gripper, the object
# it carries and the forearm/wrist links (robot0_link4..7) are protected against the identified obstacle
# and the pedestal it stands on. One CBF row per (protected ellipsoid, obstacle) pair.
defaults:
  - aegis
  - _self_

name: aegis_wb
grounding:
  obstacle_set: with_support
  carried_object: true
fit:
  protect: [gripper, carried_object, arm]
  max_obstacles: 2
cbf:
  escape: {}                  # a policy blocked for 10 steps is steered up over the obstacle (StallEscape defaults)
