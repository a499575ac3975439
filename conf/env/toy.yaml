# The pure-numpy toy world (milliseconds per episode): same info keys and scene interface.
name: toy
id: aegis_gym/ToyEllipsoid-v0
scenarios: [[toy, 0, I], [toy, 0, II], [toy, 1, I], [toy, 1, II]]   # task 1 adds two distractors
scenario_args: [task, level]
episodes_per_scenario: 50
suites: all
tasks: [0]
levels: [II]
episodes: [0, 1, 2]
horizon: null                 # null = the toy default (200)
kwargs:                       # the rest of ToyEllipsoidEnv's arguments
  cameras: []                 # agentview | backview (observation images; perception renders on demand)
  observation_images: on_request   # render them only for the steps the policy reads (Policy.needs_images)
  camera_size: 64
  rgb: true
  depth: false
  segmentation: false
  scene_camera_size: 64       # perception frames (scene.camera_frame)
