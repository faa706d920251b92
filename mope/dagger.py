"""Dataset aggregation on the learner's own states (DAgger, Ross et al. 2011), task by task.

A cloned policy drifts off the expert's states, where it (and MoPE's gate) was never trained: on
MetaDrive the gate that routes 0.88–0.96 of the circular expert's states right routes only 0.65–0.80
of the learner's own (docs/results.md, session 7). ``continual.dagger`` closes that gap inside a
task: after the task's training, the learner drives ``episodes`` train-seed episodes of the task's
scenario; the task's expert labels every state it visited (its mean action and its Gaussian, as in
the datasets); those rows join the task's data W_t; the learner trains ``steps`` more steps on it.
``rounds`` times. The expert of the current task is the one that made W_t, so nothing the stream
does not already have is used; the held-out eval seeds are never driven.

The aggregated rows are saved as ``dagger/task_<t>.pt`` in the run folder, so a resumed run
rebuilds the same W_t (and reservoir) as an unbroken one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDict

from mope.config import require
from mope.envs.scenarios import ScenarioSpec

#: The folder of the run that holds the aggregated rows.
DAGGER_DIR = "dagger"
_KEYS = ("observation", "action", "action_loc", "action_scale")


def check_dagger_config(d: Any) -> None:
    """Validates ``continual.dagger``; raises :class:`~mope.errors.ConfigError` naming the key."""
    integer = lambda v: isinstance(v, int) and not isinstance(v, bool)  # noqa: E731
    require(integer(d.rounds) and d.rounds >= 0, "continual.dagger.rounds",
            f"got {d.rounds!r}; it must be an integer >= 0 (0: no aggregation)")
    require(integer(d.episodes) and d.episodes > 0, "continual.dagger.episodes",
            f"got {d.episodes!r}; it must be a positive integer (learner episodes per round)")
    require(integer(d.steps) and d.steps > 0, "continual.dagger.steps",
            f"got {d.steps!r}; it must be a positive integer (gradient steps after each round)")


def dagger_seeds(spec: ScenarioSpec, n: int, seed: int, task: int, round_: int) -> list[int]:
    """``n`` distinct seeds of ``spec``'s *train* range for round ``round_`` of task ``task``
    (the run seed, task and round seed the draw; the held-out eval seeds are never drawn)."""
    rng = np.random.default_rng([int(seed), 7919, int(task), int(round_)])
    n = min(int(n), int(spec.train_seeds.num))
    picks = rng.choice(spec.train_seeds.num, size=n, replace=False)
    return sorted(int(spec.train_seeds.start + p) for p in picks)


def dagger_path(out: Path, t: int) -> Path:
    return Path(out) / DAGGER_DIR / f"task_{t}.pt"


def save_rows(path: Path, rows: TensorDict) -> None:
    from mope import safe_io

    path.parent.mkdir(parents=True, exist_ok=True)
    safe_io.save(path, {k: rows.get(k).cpu() for k in _KEYS}, what=path.name)


def load_rows(path: Path) -> TensorDict:
    from mope import safe_io

    data = safe_io.load(path, "aggregated DAgger rows", f"delete {path.parent.parent} to start the run over")
    n = len(data["observation"])
    return TensorDict({k: data[k] for k in _KEYS}, batch_size=[n])


def make_aggregator(cfg: DictConfig, spec: ScenarioSpec, t: int, runner: Any
                    ) -> Callable[[Any, Any, int], tuple[TensorDict, dict]]:
    """``aggregate(policy, method, round) -> (rows, info)`` for task ``t`` on ``spec``: the learner's
    rollouts on :func:`dagger_seeds`, labelled by the task's expert (``dataset.expert``).

    ``info`` holds the round's learner success on those train seeds and the number of rows.
    """
    from mope.experts.datasets import expert_policy_path
    from mope.experts.labelers import Labeler
    from mope.stream_steps import PolicyActor

    d = cfg.continual.dagger
    labeler = Labeler(expert_policy_path(cfg, spec.name))

    def aggregate(policy, method, round_: int) -> tuple[TensorDict, dict]:
        seeds = dagger_seeds(spec, int(d.episodes), int(cfg.seed), t, round_)
        method.begin_eval(policy)
        policy.eval()
        try:
            results = runner.run(PolicyActor(policy, method), [(spec, s) for s in seeds], record_observations=True,
                                 split="train", progress=bool(cfg.continual.progress), desc=f"dagger {spec.name} {round_}")
        finally:
            policy.train()
        seen = [torch.as_tensor(np.asarray(r.observations), dtype=torch.float32) for r in results if r.observations is not None]
        obs = torch.cat([o for o in seen if len(o)]) if any(len(o) for o in seen) else torch.zeros(0)
        rows = labeler.label(obs) if len(obs) else TensorDict({}, batch_size=[0])
        info = {"round": round_, "episodes": len(results), "rows": int(len(obs)),
                "learner_success": float(np.mean([r.success for r in results])) if results else None}
        return rows, info

    return aggregate
