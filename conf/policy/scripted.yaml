# Privileged scripted expert: solves the tasks from simulator poses, ignores obstacles.
_target_: aegis_gym.policies.make_policy
name: scripted
cameras: []   # images the env renders for the policy (privileged: reads poses, no images)
