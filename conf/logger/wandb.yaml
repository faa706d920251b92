# Offline W&B: runs land under the run folder; `wandb sync` uploads them later if wanted.
_target_: torchrl.record.loggers.WandbLogger
_partial_: true
offline: true
project: mope
