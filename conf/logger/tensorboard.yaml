_target_: torchrl.record.loggers.TensorboardLogger
_partial_: true
