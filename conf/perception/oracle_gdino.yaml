# Identify: oracle (its category phrase, e.g. "red milk carton"). Ground: GroundingDINO boxes.
# Composed of the pieces in perception/cloud, perception/identify and perception/ground.
defaults:
  - cloud@grounding: default
  - identify@grounding: oracle
  - ground@grounding: groundingdino
  - _self_

name: oracle_gdino
