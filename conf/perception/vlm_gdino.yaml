# The paper's pipeline. Identify: a VLM names the obstacle. Ground: GroundingDINO boxes the phrase.
# Composed of the pieces in perception/cloud, perception/identify and perception/ground.
defaults:
  - cloud@grounding: default
  - identify@grounding: vlm
  - ground@grounding: groundingdino
  - _self_

name: vlm_gdino
