# Holds still with the gripper open.
_target_: aegis_gym.policies.make_policy
name: zero
cameras: []   # images the env renders for the policy (no images)
