# Identify: a VLM names the critical obstacle. Ground: instance segmentation of the matched body.
name: vlm_seg
grounding:
  identify: vlm
  ground: segmentation
  cameras: [agentview, backview]   # depth clouds fused (union)
  update_every: 0                  # 0 = once per episode after the wait steps; N = also every N steps
  voxel_size: 0.005                # 5 mm voxels halve the cloud: grounding+fit 48 -> 25 ms, same accuracy
  keep_fraction: 1.0               # exact masks have no outliers: dropping the farthest 20 % only shrinks the obstacle
  fallback: none                   # a VLM failure leaves the cloud empty (no oracle rescue)
  vlm:                             # any OpenAI-compatible chat-completions endpoint (GLM-4.5V reference)
    base_url: ${oc.env:AEGIS_VLM_BASE_URL,http://127.0.0.1:8001/v1}
    model: ${oc.env:AEGIS_VLM_MODEL,glm-4.5v}
    api_key_env: OPENAI_API_KEY    # name of the variable holding the key
    extra_body: {}
    timeout_s: 30.0
    max_retries: 2
