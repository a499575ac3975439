# SafeLIBERO on LIBERO/robosuite/MuJoCo: 4 suites x 4 tasks x 2 levels x 50 init states.
name: safelibero
id: aegis_gym/SafeLIBERO-v0
scenarios: aegis_gym.envs:list_scenarios   # the 32 valid (suite, task, level) combinations
scenario_args: [suite, task, level]         # scenario fields passed to gymnasium.make
episodes_per_scenario: 50                   # init states per scenario ("all")
# Selection: a list, a single value or `all`; episodes also as "start:stop[:step]".
suites: [spatial]             # spatial | object | goal | long (default: spatial task 2 level II, episodes 1, 4, 6, where the
tasks: [2]                    #   bare expert hits the obstacle in all three and +filter=aegis_wb in none); 0..3 (goal task 3 is a different task at level II)
levels: [II]                  # I (obstacle near the target) | II (on the motion path)
episodes: [1, 4, 6]
horizon: null                 # policy steps; null = the suite's (300, long 550)
data_root: null               # the SafeLIBERO data pack; null = $AEGIS_SAFELIBERO_ROOT or `aegis-gym download`'s folder
kwargs:                       # the rest of SafeLiberoEnv's arguments
  cameras: ${policy.cameras}   # render only what the policy reads (perception renders on demand)
  observation_images: on_request   # render them only for the steps the policy reads (Policy.needs_images)
  camera_size: ${oc.select:policy.camera_size,128}   # the policy's (VLAs: 256), else 128
  rgb: true
  depth: false
  segmentation: false
  shadows: false
  scene_camera_size: 256      # perception frames (scene.camera_frame)
  data_root: ${env.data_root}
