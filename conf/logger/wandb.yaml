# Weights & Biases (pip install 'aegis_gym[wandb]'); WANDB_MODE=offline works without network.
_target_: aegis_gym.pipeline.loggers.WandbLogger
project: aegis_gym
entity: null
mode: null          # online | offline | disabled | null (= $WANDB_MODE)
tags: []
group: ${experiment_name}
