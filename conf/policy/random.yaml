# Uniform random pose deltas (reseeded per episode from the run seed).
_target_: aegis_gym.policies.make_policy
name: random
cameras: []   # images the env renders for the policy (no images)
seed: 0
scale: 1.0
gripper: -1.0
