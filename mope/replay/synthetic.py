"""Synthetic task streams with a known answer, for tests and simulator-free studies of the methods.

:func:`cluster_stream`: three tasks whose inputs come from distinct Gaussian clusters (so the
input identifies the task) and whose targets are each task's own nonlinear map
``tanh(atanh(offset_k) + A_k (x − μ_k))``; ``mu_scale`` sets how far apart the clusters are, ``spread``
their width and ``gain`` how steep each map is (harder to imitate from a few samples).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

#: Each task's action at its cluster's centre.
OFFSETS = ((0.6, -0.6), (-0.6, 0.6), (0.6, 0.6))


def cluster_stream(seed: int = 0, n_train: int = 512, n_test: int = 256, obs_dim: int = 259, action_dim: int = 2,
                   mu_scale: float = 0.15, spread: float = 0.1, gain: float = 3.0):
    """``(train, test)``: per task, TensorDicts ``[n]`` with ``observation`` and ``action``."""
    g = torch.Generator().manual_seed(seed)
    offsets = torch.tensor(OFFSETS)[:, :action_dim]
    train, test = [], []
    for k in range(len(OFFSETS)):
        mu = mu_scale * torch.randn(obs_dim, generator=g)
        A = gain * torch.randn(action_dim, obs_dim, generator=g) / obs_dim**0.5

        def sample(n, mu=mu, A=A, k=k):
            x = mu + spread * torch.randn(n, obs_dim, generator=g)
            return TensorDict({"observation": x, "action": torch.tanh(torch.atanh(offsets[k]) + (x - mu) @ A.T)}, [n])

        train.append(sample(n_train))
        test.append(sample(n_test))
    return train, test
