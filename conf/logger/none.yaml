_target_: aegis_gym.pipeline.loggers.NullLogger
