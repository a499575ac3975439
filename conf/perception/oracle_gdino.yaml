# Identify: oracle (its category phrase, e.g. "red milk carton"). Ground: GroundingDINO boxes.
name: oracle_gdino
grounding:
  identify: oracle
  ground: groundingdino
  cameras: [agentview, backview]   # depth clouds fused (union)
  update_every: 0                  # 0 = once per episode after the wait steps; N = also every N steps
  voxel_size: 0.005                # 5 mm voxels halve the cloud: grounding+fit 48 -> 25 ms, same accuracy
  fallback: none                   # a detector miss leaves the cloud empty (no oracle rescue)
  detector:                        # transformers GroundingDINO (pip install -e ".[torch]")
    model: ${oc.env:AEGIS_GDINO_MODEL,IDEA-Research/grounding-dino-tiny}   # local path or hub id
    device: cpu
    box_threshold: 0.35
    text_threshold: 0.25
    local_files_only: false
