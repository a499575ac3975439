# aegis_gym experiments. `python run.py --help` lists the groups and presets; docs/pipeline.md explains them.
# The safety layer is not in the defaults: `+filter=aegis` (or aegis_t) adds it; without it the bare
# policy runs under the same collision monitor.
defaults:
  - _self_
  - env: safelibero
  - policy: scripted
  - perception: oracle_seg
  - launcher: basic
  - logger: none
  - experiment: null
  - override hydra/help: aegis

experiment_name: ${env.name}    # first level of the run directory
variant: ""                     # extra method label in tables (ablation presets set it, e.g. alpha=5)
run_dir: null                   # null = Hydra's output dir; set it when calling run(cfg) directly
workers: 1                      # episode worker processes of this job (spawned, one simulator each)
seed: 0                         # per-episode seeds derive from (seed, scenario, episode)
progress: true                  # tqdm bar: episodes done, running CAR/TSR, ETA

monitor:                        # CollisionMonitorWrapper (always on, with or without the filter)
  displacement_threshold_m: 0.001

output:
  sample_episodes: 2            # per scenario, the first N selected episodes keep h traces (and videos)
  plots: true
  video: false                  # mp4 of the sampled episodes (needs the `video` extra: imageio)
  video_fps: 20

resume:
  retry_errors: true            # rerun episodes recorded with status=error
  # Keys that may change between reruns into the same run directory; any other change is refused.
  ignore:
    - env.suites
    - env.tasks
    - env.levels
    - env.episodes
    - env.data_root
    - env.kwargs.data_root
    - policy.host
    - policy.port
    - policy.api_key_env
    - policy.timeout_s
    - policy.connect_deadline_s
    - policy.max_retries
    - perception.grounding.vlm.base_url
    - perception.grounding.vlm.api_key_env
    - perception.grounding.vlm.timeout_s
    - perception.grounding.vlm.max_retries
    - perception.grounding.detector.device
    - perception.grounding.detector.local_files_only

hydra:
  callbacks:
    multirun_report:               # after -m: one merged table in <sweep dir>/report/
      _target_: aegis_gym.pipeline.callbacks.MultirunReport
  run:
    dir: runs/${experiment_name}/${policy.name}-${oc.select:filter.name,none}
  sweep:
    dir: runs/${experiment_name}
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [experiment, launcher, logger, workers, progress, run_dir, output.plots, output.video]
