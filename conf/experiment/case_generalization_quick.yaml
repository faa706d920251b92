# @package _global_
# Case generalization with small budgets, as a quick check of the whole grid (not the paper's numbers).
#   python train.py +experiment=case_generalization_quick -m seed=0,1,2 hydra/launcher=joblib hydra.launcher.n_jobs=2
# Measured on the shared 2-core CPU machine (docs/results.md): 13 min 24 s for the 12 jobs on highway-env
# (env=highway, 2 at a time), about 30 min on MetaDrive (session 3, other jobs sharing the cores).
defaults:
  - case_generalization
  - _self_

experiment_name: case_generalization_quick

continual:
  steps_per_task: 1000
  log_every: 50
  eval:
    episodes: 5
    num_workers: 0

case_generalization:
  iterations: 2
  eval_episodes: 10
  probe_episodes: 10
  num_workers: 0
