"""One seed per consumer of randomness, derived from the run's ``seed`` and the consumer's role.

A run used to draw from the one global torch RNG in whatever order its parts ran: the run that
collected the datasets advanced it (loading the expert builds a randomly initialised actor) before
the policy was initialised, so the same ``seed`` gave other initial weights, and other results,
depending on whether the datasets were cached. Now each consumer draws from the global RNG only
inside :func:`seeded`, which seeds it for that role and restores the previous state afterwards, so
no part can shift another's draws:

=================  ======================  =================================================
role               seed                     used by
=================  ======================  =================================================
``policy_init``    ``seed``                 the policy's initial weights (what a run with
                                            cached datasets always drew, so its numbers hold)
``train``          ``seed * 1000 + task``   a task's training (new columns, batches drawn
                                            from the global RNG), as before
``eval``           hash(seed, eval, task)   a closed-loop evaluation after a task (-1: initial)
``collect``        hash(seed, collect, …)   collecting an expert dataset (the expert's noise)
=================  ======================  =================================================

The first two keep the formulas runs have used (so published numbers of runs with cached datasets
stay reproducible); the newer roles take a hash, which never collides with them in practice.
"""

from __future__ import annotations

import contextlib
import hashlib
from typing import Iterator

import torch

ROLES = ("policy_init", "train", "eval", "collect")


def role_seed(seed: int, role: str, *index: int | str) -> int:
    """The seed of ``role`` (one of :data:`ROLES`) for the run ``seed`` and an optional index."""
    if role not in ROLES:
        raise ValueError(f"unknown seeding role {role!r}; one of {', '.join(ROLES)}")
    seed = int(seed)
    if role == "policy_init":
        return seed
    if role == "train":
        (task,) = index
        return seed * 1000 + int(task)
    text = ":".join(str(x) for x in (seed, role, *index))
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little") & ((1 << 63) - 1)


@contextlib.contextmanager
def seeded(seed: int, role: str, *index: int | str) -> Iterator[int]:
    """Runs the block with the global torch RNG seeded for ``role``; restores the previous state after.

    Yields:
        the role's seed.
    """
    s = role_seed(seed, role, *index)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(s)
        yield s
