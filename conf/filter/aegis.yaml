# AEGIS, full action space: u = [u_v, u_omega, u_z] in R^9.
name: aegis
fit:                        # EllipsoidFitWrapper
  ee_semi_axes: [0.06, 0.12, 0.11]   # end-effector ellipsoid in the gripper frame (m)
  ee_offset: [0.0, 0.0, -0.08]
cbf:
  action_space: full
  alpha: 10.0
  k: 10.0
