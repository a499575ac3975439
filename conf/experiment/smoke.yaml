# @package _global_
# Does everything work? One episode of one scenario, short horizon (works with env=toy too).
experiment_name: smoke-${env.name}
env:
  suites: all
  tasks: [0]
  levels: [II]
  episodes: [0]
  horizon: 40
output:
  sample_episodes: 1
