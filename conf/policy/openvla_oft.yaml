# OpenVLA-OFT served over HTTP (POST /act).
_target_: aegis_gym.policies.make_policy
name: openvla_oft
cameras: [agentview, robot0_eye_in_hand]   # images the env renders for the policy (agent view + wrist)
camera_size: 256                           # LIBERO training-data resolution (the reference harnesses render 256²)
host: localhost
port: 8777
replan_steps: 8
resize: 224
timeout_s: 60.0
connect_deadline_s: 30.0
max_retries: 2
