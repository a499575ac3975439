# Privileged scripted expert: solves the tasks from simulator poses, ignores obstacles.
_target_: aegis_gym.policies.make_policy
name: scripted
