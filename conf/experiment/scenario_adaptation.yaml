# @package _global_
# Scenario adaptation (paper §IV-B, Table 1, Fig. 3): every method on the task stream
# intersection → circular → roundabout, evaluated on all three scenarios after every task.
#   python train.py +experiment=scenario_adaptation -m seed=0,1,2            # 7 methods × 3 seeds
#   python train.py +experiment=scenario_adaptation -m seed=0,1,2 tasks=paper,reverse
#   python -m mope.report runs/continual/scenario_adaptation
# Results: runs/continual/scenario_adaptation/<backend>/<task order>/<method>/seed=<seed>/results.json
# (continual.out_dir); rerunning the command resumes each job at its first unfinished task.
stage: continual
experiment_name: scenario_adaptation

hydra:
  sweep:
    dir: runs/multirun/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      # A method on the command line (`-m method=mope,pen`) replaces this list.
      method: mope,pen,finetune,joint,er,ewc,owl
