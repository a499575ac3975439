# The obstacle's point cloud: which depth cameras are fused, how often it is rebuilt, how it is thinned.
cameras: [agentview, backview]   # depth clouds fused (union)
update_every: 0                  # 0 = once per episode after the wait steps; N = also every N steps
voxel_size: 0.005                # 5 mm voxels halve the cloud: grounding+fit 48 -> 25 ms, same accuracy
fallback: none                   # a failed identification or grounding leaves the cloud empty (no oracle rescue)
