# Identify: a VLM names the critical obstacle from the instruction and the agent view.
identify: vlm
vlm:                             # any OpenAI-compatible chat-completions endpoint (GLM-4.5V reference)
  base_url: ${oc.env:AEGIS_VLM_BASE_URL,http://127.0.0.1:8001/v1}
  model: ${oc.env:AEGIS_VLM_MODEL,glm-4.5v}
  api_key_env: OPENAI_API_KEY    # name of the variable holding the key
  extra_body: {}
  timeout_s: 30.0
  max_retries: 2
