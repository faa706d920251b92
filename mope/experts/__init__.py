"""SAC experts per scenario (TorchRL) and the expert datasets they produce.

- ``python train.py stage=expert scenario=<name> env=<backend>``: :func:`mope.experts.trainer.train_expert`
  trains (or resumes) the expert in ``runs/experts/<backend>/<scenario>/`` and writes its ``policy.pt``.
- ``python train.py stage=collect scenario=<name>``: :func:`mope.experts.datasets.run_collect`.
- For later stages: :func:`mope.experts.datasets.dataset_for` (collect-or-reuse, returns the folder),
  :func:`mope.experts.datasets.load_dataset` (folder -> TensorDict), and
  :func:`mope.experts.checkpoint.load_policy` (``policy.pt`` -> actor).
"""
