# AEGIS, full action space (docs/design.md): u = [u_v, u_omega, sigma] with the action box inside the QP.
# The paper's layer: the gripper ellipsoid against the identified obstacle. aegis_t and aegis_wb inherit it.
name: aegis
grounding:                    # merged over perception.grounding (ObstacleGroundingWrapper)
  obstacle_set: identified    # identified | with_support (+ its pedestal) | non_task (every non-task object; segmentation only)
  carried_object: false       # ground what the gripper holds when a grasp closes
fit:                          # EllipsoidFitWrapper
  protect: [gripper]          # any of gripper, carried_object, arm
  arm_links: [robot0_link4, robot0_link5, robot0_link6, robot0_link7]   # the links `arm` protects
  max_obstacles: 1            # obstacle slots (with_support needs 2)
  gripper_geometry: paper     # paper: ee_semi_axes at ee_offset | collision_mesh: the MVEE of the gripper's meshes | parts: hand and fingers, gripper_pieces each (slots gripper#<i>)
  clearance: 0.0              # m added to every obstacle semi-axis (the cameras see the near faces only)
  carried_clearance: 0.0      # m added to every semi-axis of the carried object's ellipsoid (it can shift in the grasp)
  ee_semi_axes: [0.06, 0.12, 0.11]   # gripper ellipsoid in the end-effector frame (m); = aegis_gym.geometry.gripper
  ee_offset: [0.0, 0.0, -0.08]
  min_semi_axis: 0.005               # smallest obstacle semi-axis (flat or thin clouds)
  obstacle_pieces: 1          # ellipsoids per obstacle: its hull cut in slabs along the longest axis (max_obstacles >= members x pieces)
  link_pieces: 1              # ellipsoids per arm link, cut the same way (slots <link>#<i>)
  gripper_pieces: 1           # ellipsoids per gripper part (gripper_geometry: parts), cut the same way
cbf:                          # CBFActionWrapper
  mode: full
  alpha: 10.0                 # class-K gain: h_dot >= -alpha (h - margin)
  k: 10.0                     # virtual-state gain (z climbs toward the max-h direction)
  gain: 0.2                   # the paper's action -> velocity factor (sets the QP weights)
  dt: 0.05                    # control period (20 Hz)
  margin: 0.0                 # clearance the rows keep (m)
  rotation: keep              # translational mode: keep (applied and certified) | zero (the authors' code)
  rotation_rate: 10.0         # model rad/s per rotation unit: 10 = OSC_POSE (0.5 rad per 0.05 s step); 1 = the paper's model
  drift: true                 # arm rows include the posture null-space drift
  escape: null                # null: the paper's (a blocked policy stays blocked) | {} : StallEscape defaults (aegis_wb)
  observer: null              # null: the paper's (the command is the motion) | {} : TrackingObserver defaults, tracking_ratio 0.25 (aegis_wb)
  near_distance: 0.15         # m: a (protected ellipsoid, obstacle) pair farther apart than this gets no row that step
  z_refine: 0                 # ascent steps of h over each row's virtual vector before its row (0: the paper's virtual state)
  release_guard: false        # true: the gripper stays closed while opening would drop the carried object on an obstacle
  enforce: true               # false: record h and the would-be correction, apply the nominal action
