# Elastic weight consolidation: loss_ewc = lambda/2 sum_k F_k (theta - theta*_k)^2.
defaults:
  - common/imitation@_here_
  - _self_
  # The network this method trains (`policy=<name>` on the command line replaces it).
  - override /policy@_global_.policy: mlp

_target_: mope.cl_baselines.ewc.EWC
name: ewc
# λ = 1e5 since session 15: the best final average on the validation block (offset 400) of the
# full-budget sweeps 1e3–1e6, on highway-env (seed 0: 0.317, against 0.033 at 1e3) and MetaDrive
# (mean of seeds 0–1: 0.542, a tie with 1e3's 0.533; 100 gave 0.433 on seed 0); the order of the
# Laplace-consistent scale for a batch-mean MSE on 50k rows. docs/results.md, "EWC's λ".
ewc_lambda: 100000.0
# States of each finished task the diagonal Fisher averages over.
fisher_samples: 1024
# Fixed std of the Gaussian policy likelihood (rescales the Fisher).
sigma: 1.0
# separate (one penalty per earlier task) | online (running Fisher, decay gamma)
mode: separate
gamma: 1.0
# Floor on each Fisher entry, as a fraction of the mean Fisher (0: the plain diagonal Fisher). The
# plain penalty leaves ReLU units that are off on a task's states free, and the next task switches
# them on there (docs/results.md, "Why EWC forgets").
fisher_floor: 0.0
