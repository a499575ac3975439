# @package _global_
# The full SafeLIBERO protocol: 4 suites x 4 tasks x 2 levels x 50 episodes = 1600 episodes.
# python run.py experiment=safelibero [policy=pi05] [+filter=aegis] [workers=2]
experiment_name: safelibero
env:
  suites: all
  tasks: all
  levels: all
  episodes: all
