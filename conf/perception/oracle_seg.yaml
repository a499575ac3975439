# Identify: the scenario's active obstacle (oracle). Ground: exact instance segmentation.
# Composed of the pieces in perception/cloud, perception/identify and perception/ground.
defaults:
  - cloud@grounding: default
  - identify@grounding: oracle
  - ground@grounding: segmentation
  - _self_

name: oracle_seg
grounding:
  fallback: oracle                 # privileged end to end: an obstacle hidden from the cameras falls back to the oracle
