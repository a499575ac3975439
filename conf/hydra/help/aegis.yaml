# `python run.py --help`
app_name: aegis_gym
header: |-
  aegis_gym experiments: evaluate a policy on SafeLIBERO (or the toy env) with or without the
  AEGIS safety layer, and write episodes.jsonl, summary.json, table.md/.csv and plots to the run dir.

  usage: python run.py [group=option ...] [key=value ...]        one job
         python run.py -m [group=a,b ...] [key=v1,v2 ...]        a multirun (one job per combination)
footer: |-
  Examples:
    python run.py                                       scripted expert, spatial task 2 level II, 3 episodes
    python run.py +filter=aegis                         the same with the safety layer (the paper's: gripper only)
    python run.py +filter=aegis_wb                      the whole-robot layer: gripper, carried object, arm, pedestal
    python run.py env=toy policy=random env.episodes=0:20 workers=2
    python run.py experiment=safelibero policy=pi05 +filter=aegis_t policy.host=gpu-node
    python run.py -m +filter=aegis,aegis_t launcher=joblib
    python run.py experiment=ablation_alpha launcher=slurm hydra.launcher.partition=gpu
    aegis-gym report runs/safelibero --out report       merge run directories into one table

  Selection (env group): env.suites / env.tasks / env.levels take a list, one value or `all`;
  env.episodes takes a list [0,1,2], a range "0:50" or "0:50:5", or `all`. env.horizon shortens episodes.
  Run directory: runs/<experiment_name>/<policy>-<filter> (multirun: runs/<experiment_name>/<overrides>);
  rerunning the same command resumes it. Print the composed config with --cfg job.
template: |-
  ${hydra.help.header}

  == Config groups (group=option; `+filter=...` adds the safety layer) ==

  $APP_CONFIG_GROUPS
  == Presets (experiment=NAME) ==

  safelibero             the full protocol: 4 suites x 4 tasks x 2 levels x 50 episodes (1600)
  smoke                  one episode of one scenario, short horizon: does everything work?
  ablation_alpha         CBF class-K gain alpha (multirun, with the filter)
  ablation_k             virtual-state gain k (multirun)
  ablation_ee_size       end-effector ellipsoid scale (multirun)
  ablation_perception    identify x ground: oracle_seg, oracle_gdino, vlm_seg, vlm_gdino (multirun)
  ablation_action_space  translational (aegis_t) vs full action space (aegis) (multirun)
  ablation_protection    gripper only, + carried object, + arm links, + pedestal (= aegis_wb) (multirun)

  ${hydra.help.footer}
