# pi0.5 served by openpi's websocket server (`serve_policy.py --env LIBERO`).
_target_: aegis_gym.policies.make_policy
name: pi05
cameras: [agentview, robot0_eye_in_hand]   # images the env renders for the policy (agent view + wrist)
camera_size: 256                           # LIBERO training-data resolution (the reference harnesses render 256²)
host: localhost
port: 8000
api_key_env: null          # name of an environment variable holding an API key
replan_steps: 5
resize: 224
timeout_s: 60.0
connect_deadline_s: 30.0   # unreachable at start for this long -> fail fast, nothing runs
max_retries: 2
