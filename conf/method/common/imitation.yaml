# Options every continual method takes (mope/cl_baselines/base.py: Method), included by each
# conf/method/<name>.yaml through its defaults list (`- common/imitation@_here_`).
# Imitation loss: mse (eq. 5) | kl (needs action_loc / action_scale in the data).
imitation: mse
# Batch key of the expert action (the mse target).
target_key: action
# kl only: action_loc / action_scale are the expert's Gaussian before its tanh (as the datasets store it).
expert_pre_tanh: true
# Seeds the method's own draws (the split of each batch, OWL's bandit); per task it is seed + task.
seed: ${seed}
