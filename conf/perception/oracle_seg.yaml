# Identify: the scenario's active obstacle (oracle). Ground: exact instance segmentation.
name: oracle_seg
grounding:
  identify: oracle
  ground: segmentation
  cameras: [agentview, backview]   # depth clouds fused (union)
  update_every: 0                  # 0 = once per episode after the wait steps; N = also every N steps
  voxel_size: 0.005                # 5 mm voxels halve the cloud: grounding+fit 48 -> 25 ms, same accuracy
  keep_fraction: 1.0               # exact masks have no outliers: dropping the farthest 20 % only shrinks the obstacle
  fallback: oracle
