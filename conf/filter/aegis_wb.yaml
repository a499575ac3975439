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
  gripper_geometry: parts     # the hand and each finger, gripper_pieces ellipsoids each, posed by their bodies
  gripper_pieces: 3
  obstacle_pieces: 2          # one ellipsoid round a mug or a box overshoots its top by up to sqrt(3) of its half-height
  link_pieces: 3
  max_obstacles: 4            # obstacle + pedestal, 2 pieces each
  carried_clearance: 0.01     # 1 cm round the carried object: its pose is the grasp's, and it shifts in the fingers
cbf:
  escape: {}                  # a policy blocked for 10 steps is steered up over the obstacle; not while it closes or opens the gripper (StallEscape defaults, grasp_steps 15)
  observer: {}                # the end effector's measured motion the last action does not explain is its drift
  margin: 0.001               # 1 mm: the one-step lag of the observer after a sudden command (docs/design.md, "The tracking observer")
  z_refine: 4                 # each row's virtual vector climbs to the ellipsoids' distance first (docs/design.md, "The virtual vector's lag")
  release_guard: true         # the carried object is not let go over an obstacle (docs/design.md, "The release guard")
