# Identify: the scenario's active obstacle (oracle). Ground: exact instance segmentation.
name: oracle_seg
grounding:
  identify: oracle
  ground: segmentation
  cameras: [agentview, backview]   # depth clouds fused (union)
  update_every: 0                  # 0 = once per episode after the wait steps; N = also every N steps
  fallback: oracle
