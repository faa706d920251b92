# Every output goes under runs/: one folder per run, one per sweep job.
run:
  dir: runs/${stage}/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: runs/multirun/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.override_dirname}
job:
  chdir: false
  config:
    override_dirname:
      kv_sep: "="
      item_sep: ","
      exclude_keys: []
