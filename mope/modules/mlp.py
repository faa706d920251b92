"""Plain MLP policy network and the multi-head network OWL uses."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn
from torchrl.modules import MLP as _TorchRLMLP

from mope.config import require
from mope.modules.squash import get_squash


class MLPPolicyNet(nn.Module):
    """ReLU MLP from observation to a squashed action (the BC baselines' network).

    Args:
        obs_dim: observation size (from the env spec).
        action_dim: action size (from the env spec).
        hidden_sizes: hidden widths.
        squash: ``tanh`` | ``clamp`` | ``none``.
    """

    out_keys = ("action",)

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256),
        squash: str = "tanh",
    ) -> None:
        super().__init__()
        self.net = _TorchRLMLP(
            in_features=obs_dim,
            out_features=action_dim,
            num_cells=list(hidden_sizes),
            activation_class=nn.ReLU,
        )
        self.squash_name = squash
        self._squash = get_squash(squash)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self._squash(self.net(observation))


class MultiHeadNet(nn.Module):
    """A shared ReLU trunk and one linear head per task (OWL's network).

    The active head (:attr:`head`) acts; training sets it to the task's head, OWL's bandit sets
    it at test time. ``forward(observation, head=None)`` can pick another head explicitly.

    Args:
        obs_dim: observation size (from the env spec).
        action_dim: action size (from the env spec).
        hidden_sizes: trunk widths; the last one is the heads' input.
        num_heads: heads to start with.
        squash: ``tanh`` | ``clamp`` | ``none``.
    """

    out_keys = ("action",)

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256),
        num_heads: int = 1,
        squash: str = "tanh",
    ) -> None:
        super().__init__()
        require(len(hidden_sizes) >= 1, "policy.hidden_sizes", "give at least one hidden width")
        self.trunk = _TorchRLMLP(
            in_features=obs_dim,
            out_features=hidden_sizes[-1],
            num_cells=list(hidden_sizes[:-1]),
            activation_class=nn.ReLU,
            activate_last_layer=True,
        )
        self.action_dim = action_dim
        self.heads = nn.ModuleList()
        self.head = 0
        self.squash_name = squash
        self._squash = get_squash(squash)
        for _ in range(num_heads):
            self.add_head()

    @property
    def num_heads(self) -> int:
        return len(self.heads)

    def add_head(self) -> int:
        """Adds a freshly initialised head; returns its index (the active head is unchanged)."""
        head = nn.Linear(self.trunk[-2].out_features, self.action_dim)
        if len(self.heads):
            head = head.to(self.heads[0].weight.device)
        self.heads.append(head)
        return len(self.heads) - 1

    def set_head(self, index: int) -> None:
        """Makes head ``index`` the acting one."""
        require(0 <= index < len(self.heads), "head", f"no head {index}; have {len(self.heads)}")
        self.head = int(index)

    def forward(self, observation: torch.Tensor, head: int | None = None) -> torch.Tensor:
        h = self.trunk(observation)
        return self._squash(self.heads[self.head if head is None else head](h))

    def all_heads(self, observation: torch.Tensor) -> torch.Tensor:
        """Every head's action, ``[..., num_heads, action_dim]``."""
        h = self.trunk(observation)
        return self._squash(torch.stack([head(h) for head in self.heads], -2))
