# @package _global_
# Ablation (paper §IV-D, Fig. 5): MoPE against PEN (the same progressive columns, no gate) on the
# scenario-adaptation stream, with its budgets.
#   python train.py +experiment=ablation -m seed=0,1,2
#   python -m mope.report runs/continual/ablation
# The gate analysis (Fig. 6) is not a run of its own: the report reads the gate weights that every
# MoPE run records (results.json["gates"]), here or in scenario_adaptation.
defaults:
  - scenario_adaptation
  - _self_

experiment_name: ablation

hydra:
  sweeper:
    params:
      method: mope,pen
