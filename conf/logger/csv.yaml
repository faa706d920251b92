_target_: torchrl.record.loggers.CSVLogger
_partial_: true
