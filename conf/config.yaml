# mope — top-level config. Groups mirror the code folders (see README "Configuration").
# `scenarios` holds every scenario spec (one file each in conf/scenarios/, so that
# `scenarios.<name>.<field>=...` changes one); `scenario` names the one that single-scenario stages
# (expert, collect) use: `python train.py scenario=roundabout`. (The folder is not called `scenario/`
# because Hydra would then read `scenario=roundabout` as a config-group choice.)
defaults:
  - env: metadrive
  - scenarios@scenarios.intersection: intersection
  - scenarios@scenarios.circular: circular
  - scenarios@scenarios.roundabout: roundabout
  - scenarios@scenarios.urban: urban
  - expert: sac
  - dataset: default
  - logger: tensorboard
  - hydra: default
  - _self_

# What `python train.py` does: demo (build every scenario and drive it with the scripted driver).
stage: demo
scenario: intersection
seed: 0
# Torch CPU threads per process (1 is fastest for the small networks used here).
num_threads: 1

demo:
  # Scenarios the demo drives, one episode each (a name list; defaults to all four).
  scenarios: [intersection, circular, roundabout, urban]
  episodes: 1
  # Cap on steps per demo episode (the scenario horizon applies too).
  max_steps: 400
