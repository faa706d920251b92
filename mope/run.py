"""The one place that orders mope's stages: ``run(cfg)`` dispatches on ``cfg.stage``.

Each stage is a plain function ``fn(cfg, run_dir) -> dict`` in its own module, imported only
when selected (so ``stage=demo`` never imports the learning code). Tests call :func:`run` with a
config from :func:`mope.config.compose`.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any, Callable

from omegaconf import DictConfig

from mope.config import check_choice, require

#: stage name -> "module:function".
STAGES: dict[str, str] = {
    "demo": "mope.demo:run_demo",
    "expert": "mope.experts.trainer:train_expert",
    "collect": "mope.experts.datasets:run_collect",
    "expert_eval": "mope.experts.evaluate:run_expert_eval",
    "expert_select": "mope.experts.select:run_expert_select",
    "continual": "mope.continual:run_continual",
    "case_generalization": "mope.case_generalization:run_case_generalization",
}


def register_stage(name: str, target: str) -> None:
    """Adds a stage (``"package.module:function"``) that ``stage=<name>`` selects."""
    STAGES[name] = target


def _resolve(target: str) -> Callable[..., Any]:
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def run_dir_of(cfg: DictConfig) -> Path:
    """The current run's output folder: Hydra's run dir, or ``cfg.run_dir`` outside Hydra."""
    if cfg.get("run_dir"):
        return Path(cfg.run_dir)
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        return Path(cfg.hydra.run.dir) if "hydra" in cfg else Path("runs") / str(cfg.stage)


def validate(cfg: DictConfig) -> None:
    """Start-up checks every stage shares: the stage, the backend, ``seed`` and ``num_threads``, the
    keys and types of every stage section (:mod:`mope.schema`), the scenario name and every scenario
    spec, so that a wrong value fails before any dataset, simulator or training starts.

    Raises:
        ConfigError: naming the key, what is wrong and the valid choices.
    """
    from mope.envs.scenarios import BACKENDS, ScenarioSpec
    from mope.schema import check_sections

    check_choice(cfg.stage, STAGES, "stage")
    check_choice(cfg.env.backend, (*BACKENDS, "toy"), "env.backend")
    seed = cfg.get("seed")
    require(isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0, "seed",
            f"got {seed!r}; it must be an integer >= 0")
    threads = cfg.get("num_threads", 1)
    require(isinstance(threads, int) and not isinstance(threads, bool) and threads > 0, "num_threads",
            f"got {threads!r}; it must be an integer > 0 (torch CPU threads per process)")
    check_sections(cfg)
    check_choice(cfg.scenario, list(cfg.scenarios.keys()), "scenario")
    for name, node in cfg.scenarios.items():
        ScenarioSpec.from_config(name, node)


def locked_folder(cfg: DictConfig) -> tuple[Path, str] | None:
    """The folder a stage writes its resumable state to, and the key naming it (``None``: the stage
    writes only its own run folder). :func:`run` holds a :class:`~mope.lock.FolderLock` on it."""
    if cfg.stage == "expert":
        return Path(str(cfg.expert.out_dir)), "expert.out_dir"
    if cfg.stage in ("continual", "case_generalization") and cfg.continual.get("out_dir"):
        return Path(str(cfg.continual.out_dir)), "continual.out_dir"
    return None


def run(cfg: DictConfig) -> dict:
    """Validates the config and runs ``cfg.stage``.

    Returns:
        The stage's result dict (also what Hydra's multirun collects per job).
    """
    import torch

    from mope.lock import FolderLock

    validate(cfg)
    stage = cfg.stage
    torch.set_num_threads(int(cfg.get("num_threads", 1)))
    torch.manual_seed(int(cfg.seed))
    run_dir = run_dir_of(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    fn = _resolve(STAGES[stage])
    folder = locked_folder(cfg)
    if folder is None:
        return fn(cfg, run_dir)
    with FolderLock(*folder):
        return fn(cfg, run_dir)
