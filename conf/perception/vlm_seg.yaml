# Identify: a VLM names the critical obstacle. Ground: instance segmentation of the matched body.
# Composed of the pieces in perception/cloud, perception/identify and perception/ground.
defaults:
  - cloud@grounding: default
  - identify@grounding: vlm
  - ground@grounding: segmentation
  - _self_

name: vlm_seg
