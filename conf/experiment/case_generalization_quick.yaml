# @package _global_
# Case generalization with small budgets, as a quick check of the whole grid (not the paper's numbers).
#   python train.py +experiment=case_generalization_quick -m seed=0,1,2 hydra/launcher=joblib hydra.launcher.n_jobs=2
# Cost ESTIMATE (not a measurement): the stream as in scenario_adaptation_quick (≈ 2–4 min per run), then
# per iteration 10 evaluation + 10 probe episodes + the labeler on the failure seeds, at most 1500 steps
# each (urban's horizon) at ~300 env steps/s: ≤ 2.5 min, usually far less; ≈ 10 min per run at worst,
# 12 runs on 2 cores ≈ 60 min at worst.
defaults:
  - case_generalization
  - _self_

experiment_name: case_generalization_quick

continual:
  steps_per_task: 1000
  log_every: 50
  eval:
    episodes: 5
    num_workers: 1

case_generalization:
  iterations: 2
  eval_episodes: 10
  probe_episodes: 10
  num_workers: 1
