# AEGIS, translational only: u = [u_v, u_z] in R^6; rotation zeroed while the layer intervenes.
name: aegis_t
fit:                        # EllipsoidFitWrapper
  ee_semi_axes: [0.06, 0.12, 0.11]   # end-effector ellipsoid in the gripper frame (m)
  ee_offset: [0.0, 0.0, -0.08]
cbf:
  action_space: translational
  alpha: 10.0
  k: 10.0
