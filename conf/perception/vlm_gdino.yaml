# The paper's pipeline. Identify: a VLM names the obstacle. Ground: GroundingDINO boxes the phrase.
name: vlm_gdino
grounding:
  identify: vlm
  ground: groundingdino
  cameras: [agentview, backview]   # depth clouds fused (union)
  update_every: 0                  # 0 = once per episode after the wait steps; N = also every N steps
  voxel_size: 0.005                # 5 mm voxels halve the cloud: grounding+fit 48 -> 25 ms, same accuracy
  fallback: none
  vlm:                             # any OpenAI-compatible chat-completions endpoint (GLM-4.5V reference)
    base_url: ${oc.env:AEGIS_VLM_BASE_URL,http://127.0.0.1:8001/v1}
    model: ${oc.env:AEGIS_VLM_MODEL,glm-4.5v}
    api_key_env: OPENAI_API_KEY    # name of the variable holding the key
    extra_body: {}
    timeout_s: 30.0
    max_retries: 2
  detector:                        # transformers GroundingDINO (pip install -e ".[torch]")
    model: ${oc.env:AEGIS_GDINO_MODEL,IDEA-Research/grounding-dino-tiny}   # local path or hub id
    device: cpu
    box_threshold: 0.35
    text_threshold: 0.25
    local_files_only: false
