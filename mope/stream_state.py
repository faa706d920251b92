"""The learner of a stream loop (policy, method, replay) and its state as checkpoint data.

Both stream loops (:mod:`mope.continual`, :mod:`mope.case_generalization`) build the learner with
:func:`make_policy`, :func:`make_method` and :func:`make_replay`, and checkpoint it as tensors and
plain data (:mod:`mope.results` writes the file): :func:`policy_state` / :func:`restore_policy` for
the (possibly grown) policy, :func:`replay_state` / :func:`restore_data_state` for the task buffers,
the method's data sources and the reservoir. A resumed run rebuilds exactly the state an unbroken run
had at that point, down to the replay's random generators.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import torch
from torch import nn
from hydra.utils import instantiate
from omegaconf import DictConfig
from tensordict import TensorDict

from mope.errors import CheckpointError
from mope.seeding import seeded


# --------------------------------------------------------------------------------- the learner
def make_policy(cfg: DictConfig, obs_dim: int, action_dim: int) -> nn.Module:
    """The policy network of ``cfg.policy`` with sizes from the data, its initial weights drawn from
    the ``policy_init`` seed (:mod:`mope.seeding`): the same whatever ran before it.

    Args:
        cfg: the composed config (``seed``, ``policy``).
        obs_dim, action_dim: the sizes of the datasets' observations and actions.
    """
    with seeded(cfg.seed, "policy_init"):
        return instantiate(cfg.policy)(obs_dim=obs_dim, action_dim=action_dim)


def make_method(cfg: DictConfig) -> Any:
    """The continual method of ``cfg.method`` (told which network ``cfg.policy`` builds)."""
    return instantiate(cfg.method, policy=cfg.policy.name)


def make_replay(cfg: DictConfig) -> Any:
    """Per-task buffers and the reservoir history (``cfg.replay``)."""
    return instantiate(cfg.replay)


# ------------------------------------------------------------------------ replay state
def replay_state(replay: Any) -> dict:
    """What a checkpoint keeps of the replay, as tensors: the reservoir's items, its write count and
    generator, and each task buffer's generator.

    Training draws from the reservoir and the task buffers with their own generators, which moves
    them; rebuilding from the datasets alone would give another reservoir and other batches.

    Args:
        replay: the run's replay (:func:`make_replay`).

    Returns:
        ``{"history": {"data", "write_count", "rng"}, "task_rng": {task: generator state}}``, the
        ``saved`` argument of :func:`restore_data_state`.
    """
    h = replay.history
    n = len(h)
    return {"history": {"data": h.storage.get(torch.arange(n)).to("cpu") if n else None,
                        "write_count": int(h._writer._write_count),
                        "rng": None if h._rng is None else h._rng.get_state()},
            "task_rng": {t: b._rng.get_state() for t, b in replay.tasks.items() if b._rng is not None}}


def _restore_history(history: Any, saved: dict) -> None:
    """Puts :func:`replay_state`'s reservoir back into a fresh (empty) history buffer."""
    data = saved["data"]
    if data is not None and len(data):
        history.storage.set(torch.arange(len(data)), data.to(history.storage.device))
    history._writer._write_count = int(saved["write_count"])
    if saved.get("rng") is not None and history._rng is not None:
        history._rng.set_state(saved["rng"])


def restore_data_state(method: Any, replay: Any, finished: Sequence[tuple[int, TensorDict]], saved: dict | None = None) -> None:
    """Rebuilds the data state of finished tasks on resume: their task buffers, the method's data
    sources (Joint's union) and the reservoir, as the unbroken run left them.

    Args:
        method, replay: a freshly built method (its checkpointed state loaded) and replay.
        finished: ``(task index, dataset)`` of every finished task, in stream order.
        saved: :func:`replay_state` from the checkpoint (``None``: refill the reservoir from the
            datasets, which matches the unbroken run only if nothing sampled from it).
    """
    for t, data in finished:
        current = replay.task_buffer(t, data)
        method.train_data(t, current, replay.history if len(replay.history) else None)
        if saved is None:
            replay.add_to_history(t)
    if saved is not None:
        _restore_history(replay.history, saved["history"])
        for t, rng_state in saved["task_rng"].items():
            replay.tasks[t]._rng.set_state(rng_state)


# ------------------------------------------------------------------------ policy state
def policy_state(policy: nn.Module, grown: Sequence[int], obs_dim: int, action_dim: int) -> dict:
    """The policy as data: weights, which parameters train, the modules' scalar attributes (OWL's
    active head…) and ``grown``, from which :func:`restore_policy` rebuilds the grown structure
    (MoPE / PEN columns, OWL heads).

    Args:
        policy: the trained policy.
        grown: the task ids ``method.before_task`` was called with, in order.
        obs_dim, action_dim: the sizes it was built with (:func:`make_policy`).

    Returns:
        ``{"weights", "requires_grad", "attributes", "grown", "obs_dim", "action_dim"}``.
    """
    attrs = {name: {k: v for k, v in vars(m).items() if not k.startswith("_") and isinstance(v, (bool, int, float, str))}
             for name, m in policy.named_modules()}
    return {"weights": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()},
            "requires_grad": {k: bool(p.requires_grad) for k, p in policy.named_parameters()},
            "attributes": attrs, "grown": [int(t) for t in grown], "obs_dim": int(obs_dim), "action_dim": int(action_dim)}


def restore_policy(cfg: DictConfig, saved: dict, path: Path) -> nn.Module:
    """Rebuilds the policy of :func:`policy_state`: a fresh ``cfg.policy``, grown by replaying a fresh
    method's ``before_task`` over ``saved["grown"]``, then its weights, trainable flags and attributes.

    The global torch RNG is left as it was (growing draws initial weights, which the saved ones replace).

    Args:
        cfg: the config of the run that wrote the checkpoint.
        saved: :func:`policy_state`'s dict from the checkpoint.
        path: the checkpoint file (for error messages).

    Returns:
        The rebuilt policy.

    Raises:
        CheckpointError: naming ``path`` when the saved weights do not fit the rebuilt structure.
    """
    with torch.random.fork_rng(devices=[]):  # growing draws initial weights, which the saved ones replace
        policy = make_policy(cfg, saved["obs_dim"], saved["action_dim"])
        shaper = make_method(cfg)
        for t in saved["grown"]:
            policy = shaper.before_task(int(t), policy)
    try:
        policy.load_state_dict(saved["weights"])
    except (RuntimeError, KeyError) as exc:
        raise CheckpointError(f"checkpoint {path} does not fit the policy this config builds "
                              f"({str(exc).splitlines()[0]}); delete {path.parent} to start over") from exc
    params = dict(policy.named_parameters())
    for k, flag in saved["requires_grad"].items():
        if k in params:
            params[k].requires_grad_(flag)
    modules = dict(policy.named_modules())
    for name, attrs in saved["attributes"].items():
        m = modules.get(name)
        for k, v in attrs.items():
            if m is not None and k in vars(m) and type(vars(m)[k]) is type(v):
                setattr(m, k, v)
    return policy
