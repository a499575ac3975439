# Ground: GroundingDINO boxes the identified phrase (pip install -e ".[torch]").
ground: groundingdino
detector:                        # transformers GroundingDINO
  model: ${oc.env:AEGIS_GDINO_MODEL,IDEA-Research/grounding-dino-tiny}   # local path or hub id
  device: cpu
  box_threshold: 0.35
  text_threshold: 0.25
  local_files_only: false
