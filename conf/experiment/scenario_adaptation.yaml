# @package _global_
# Scenario adaptation (paper §IV-B, Table 1, Fig. 3): every method on the task stream
# intersection → circular → roundabout, evaluated on all three scenarios after every task.
#   python train.py +experiment=scenario_adaptation -m                       # 7 methods × 5 seeds (0-4)
#   python train.py +experiment=scenario_adaptation -m seed=0,1,2            # 7 methods × 3 seeds
#   python train.py +experiment=scenario_adaptation -m seed=0,1,2 tasks=paper,reverse
#   python -m mope.report runs/continual/scenario_adaptation
# Results: runs/continual/scenario_adaptation/<backend>/<task order>/<method>/seed=<seed>/results.json
# (continual.out_dir); rerunning the command resumes each job at its first unfinished task.
stage: continual
experiment_name: scenario_adaptation
continual:
  eval:
    # Table 1's row: 50 held-out episodes per scenario after the last task (20 after the others),
    # so that with 5 seeds a cell's interval can separate methods (issue #13).
    final_episodes: 50

hydra:
  sweep:
    dir: runs/multirun/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      # A method on the command line (`-m method=mope,pen`) replaces this list.
      method: mope,pen,finetune,joint,er,ewc,owl
      # Five seeds by default; `-m seed=0,1,2` on the command line replaces them.
      seed: 0,1,2,3,4
