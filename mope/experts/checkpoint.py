"""Atomic files, content hashes, and the expert's policy file (``policy.pt``).

Everything here is written as a temporary sibling and moved into place with ``os.replace``, so
a run killed mid-write leaves the previous file intact. Torch files hold only tensors and plain
containers: they load with ``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch

from mope.io import atomic_write

POLICY_FORMAT = "mope-sac-policy-v1"


def config_hash(obj: Any) -> str:
    """A stable sha256 of a JSON-serialisable value (keys sorted)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def eval_file_name(protocol: str = "heldout") -> str:
    """The name of the success quote beside a ``policy.pt`` for an evaluation ``protocol``
    (``conf/protocol/``): ``eval.json`` for the held-out protocol, ``eval-<protocol>.json`` otherwise
    (e.g. ``eval-paper.json``), so a quote of one protocol never overwrites another's."""
    return "eval.json" if protocol == "heldout" else f"eval-{protocol}.json"


def file_sha256(path: str | Path) -> str:
    """The sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to ``path`` through a temporary file and a rename."""
    atomic_write(path, lambda tmp: torch.save(obj, tmp))


def publish_dir(tmp_dir: Path, final_dir: Path) -> None:
    """Moves a fully written ``tmp_dir`` to ``final_dir`` (replacing an older one) by rename."""
    if final_dir.exists():
        old = final_dir.with_name(final_dir.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final_dir, old)
        os.replace(tmp_dir, final_dir)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp_dir, final_dir)


def recover_published(final_dir: Path) -> None:
    """Completes a :func:`publish_dir` that a kill interrupted between its two renames."""
    old = final_dir.with_name(final_dir.name + ".old")
    if not final_dir.exists() and old.exists():
        os.replace(old, final_dir)
    shutil.rmtree(final_dir.with_name(final_dir.name + ".tmp"), ignore_errors=True)


def changed_keys(old: Any, new: Any, prefix: str = "") -> list[str]:
    """The dotted keys whose values differ between two nested dicts."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new)):
            out += changed_keys(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    return [] if old == new else [prefix.rstrip(".")]


def save_policy(path: str | Path, actor: torch.nn.Module, *, obs_dim: int, action_low: torch.Tensor,
                action_high: torch.Tensor, hidden: list[int], activation: str, config: dict, frames: int,
                eval_metrics: dict | None = None) -> None:
    """Writes the small, committable policy file: actor weights, config and spec info.

    Args:
        path: where to write (``<expert dir>/policy.pt``).
        actor: the trained policy (``mope.experts.sac.make_actor``).
        obs_dim: observation size the actor reads.
        action_low, action_high: the action bounds its tanh is scaled to.
        hidden, activation: the actor's architecture.
        config: the config that identifies the expert (scenario, env, SAC settings).
        frames: env frames it was trained on.
        eval_metrics: its latest evaluation (``eval/*`` values).
    """
    atomic_torch_save({
        "format": POLICY_FORMAT,
        "actor": {k: v.detach().clone() for k, v in actor.state_dict().items()},
        "obs_dim": int(obs_dim),
        "action_dim": int(action_low.numel()),
        "action_low": action_low.tolist(),
        "action_high": action_high.tolist(),
        "hidden": [int(h) for h in hidden],
        "activation": str(activation),
        "config": config,
        "frames": int(frames),
        "eval": dict(eval_metrics or {}),
    }, path)


def load_policy_info(path: str | Path) -> dict:
    """The fields of an expert's ``policy.pt`` (sizes, config, actor weights), without building the actor.

    Raises:
        FileNotFoundError: naming the file when it is missing.
        CheckpointError: naming the file when it cannot be read, holds code, or is not a policy file.
    """
    from mope.errors import CheckpointError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"expert policy {path} does not exist; train it with `python train.py stage=expert`")
    try:
        info = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 — any unreadable file gets the same clear message
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise CheckpointError(f"expert policy {path} cannot be read ({first}); retrain or restore it") from exc
    if not isinstance(info, dict) or info.get("format") != POLICY_FORMAT:
        raise CheckpointError(f"{path} is not a mope SAC policy file (expected format {POLICY_FORMAT!r})")
    missing = [k for k in ("actor", "obs_dim", "action_dim", "action_low", "action_high", "hidden", "activation")
               if k not in info]
    if missing:
        raise CheckpointError(f"{path} is not a complete mope SAC policy file (missing {', '.join(missing)})")
    return info


def load_policy(path: str | Path):
    """Rebuilds an expert's actor from its ``policy.pt``.

    Returns:
        ``(actor, info)``: the ``ProbabilisticActor`` and the file's other fields.

    Raises:
        FileNotFoundError / CheckpointError (a ``ValueError``): naming the file when it is missing or
        not a policy file.
    """
    from torchrl.data import Bounded

    from mope.experts.sac import make_actor

    info = load_policy_info(path)
    spec = Bounded(torch.tensor(info["action_low"]), torch.tensor(info["action_high"]), shape=(info["action_dim"],))
    actor = make_actor(info["obs_dim"], spec, info["hidden"], info["activation"])
    actor.load_state_dict(info["actor"])
    return actor, info
