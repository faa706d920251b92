"""One logger object per run, built from ``conf/logger/`` on TorchRL's loggers."""

from __future__ import annotations

from pathlib import Path

from hydra.utils import instantiate
from omegaconf import DictConfig


def make_logger(cfg: DictConfig, run_dir: Path, exp_name: str):
    """Builds the configured TorchRL logger writing under ``run_dir``.

    Args:
        cfg: the composed top-level config (uses ``cfg.logger``; ``logger=null`` disables logging).
        run_dir: the run's output folder.
        exp_name: the experiment name shown in TensorBoard / W&B.

    Returns:
        A ``torchrl.record.loggers.Logger`` or None when logging is off.
    """
    if cfg.get("logger") is None:
        return None
    factory = instantiate(cfg.logger)
    target = cfg.logger._target_
    if target.endswith("WandbLogger"):
        return factory(exp_name=exp_name, save_dir=str(run_dir))
    return factory(exp_name=exp_name, log_dir=str(run_dir))
