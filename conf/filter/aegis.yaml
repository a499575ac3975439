# AEGIS, full action space: u = [u_v, u_omega, u_z] in R^9 (docs/design.md section 5).
name: aegis
fit:                          # EllipsoidFitWrapper
  ee_semi_axes: [0.06, 0.12, 0.11]   # end-effector ellipsoid in the gripper frame (m)
  ee_offset: [0.0, 0.0, -0.08]
  min_semi_axis: 0.005               # smallest obstacle semi-axis (flat or thin clouds)
cbf:                          # CBFActionWrapper
  mode: full
  alpha: 10.0                 # class-K gain: h_dot >= -alpha h
  k: 10.0                     # virtual-state gain (z climbs toward the max-h direction)
  gain: 0.2                   # action -> velocity of the model
  dt: 0.05                    # control period (20 Hz)
  enforce: true               # false: record h and the would-be correction, apply the nominal action
