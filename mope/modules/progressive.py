"""Progressive columns with lateral connections (paper eq. 10) and the PEN policy network.

Column ``i``, layer ``l`` computes ``ReLU(V_i h_i^{l-1} + Σ_{j<i} U_ij h_j^{l-1})``; the last layer is
linear. Column ``i`` reads every earlier column's previous-layer output, as the authors' code does.
The first layer has no laterals: every column reads the same observation there.

Storage: for each column and layer, ``V_i`` and all of that column's laterals ``U_ij`` are one weight
``[U_i0 | … | U_i,i-1 | V_i]`` acting on the concatenation ``[h_0, …, h_i]`` of columns ``0..i``. That
concatenation is a prefix (a view) of the one tensor holding every column's layer output, so a layer
costs one matmul per column and one concatenation, with no wasted multiply by zero blocks. The
laterals belong to the new column: ``freeze()`` freezes them with it.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from mope.config import require
from mope.modules.squash import get_squash


class ProgressiveColumns(nn.Module):
    """A growing stack of columns; ``forward`` returns every column's linear output.

    Args:
        in_features: observation size.
        out_features: action size.
        hidden_sizes: hidden widths of every column (the authors used ``[1024, 2048, 1024, 1024, 256]``).
        num_experts: columns to build now (more come with :meth:`add_expert`).
        zero_init_output: zero the new column's output layer (own weight, laterals and bias), so a
            new column outputs exactly 0 at creation (the paper's θ_0 = 0); ``"later"``: every column but
            column 0, which keeps PyTorch's default init.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        hidden_sizes: Sequence[int] = (256, 256),
        num_experts: int = 1,
        zero_init_output: bool | str = True,
    ) -> None:
        super().__init__()
        require(isinstance(zero_init_output, bool) or zero_init_output == "later", "policy.zero_init_output",
                f"must be true, false or later (every column but column 0 at 0), got {zero_init_output!r}")
        require(len(hidden_sizes) >= 1, "policy.hidden_sizes", "give at least one hidden width")
        require(num_experts >= 1, "policy.num_experts", "a column stack needs at least 1 expert")
        self.sizes = [int(in_features), *(int(h) for h in hidden_sizes), int(out_features)]
        self.zero_init_output = zero_init_output
        self.columns = nn.ModuleList()
        for _ in range(num_experts):
            self.add_expert()

    @property
    def num_experts(self) -> int:
        return len(self.columns)

    @property
    def num_frozen(self) -> int:
        """Columns whose parameters no longer require gradients."""
        return sum(not any(p.requires_grad for p in c.parameters()) for c in self.columns)

    def add_expert(self) -> int:
        """Appends a column (laterals from every existing column); returns its index."""
        i = len(self.columns)
        layers = nn.ModuleList()
        for l in range(1, len(self.sizes)):
            fan_in = self.sizes[l - 1] * (1 if l == 1 else i + 1)
            layers.append(nn.Linear(fan_in, self.sizes[l]))
        if self.zero_init_output is True or (self.zero_init_output == "later" and i > 0):
            nn.init.zeros_(layers[-1].weight)
            nn.init.zeros_(layers[-1].bias)
        device = next(self.parameters()).device if i else None
        self.columns.append(layers.to(device) if device is not None else layers)
        return i

    def freeze(self) -> None:
        """Freezes every existing column (its own layers and its laterals); drops stale gradients."""
        for column in self.columns:
            for p in column.parameters():
                p.requires_grad_(False)
                p.grad = None

    def forward(self, x: torch.Tensor, return_hidden: bool = False):
        """Runs every column.

        Args:
            x: observations ``[..., in_features]``.
            return_hidden: also return the concatenated last hidden layer ``[..., n * h_last]``
                (the features every output layer reads; eq. 14 needs them).

        Returns:
            Linear outputs ``[..., num_experts, out_features]`` (and the hidden features).
        """
        lead = x.shape[:-1]
        h = x.reshape(-1, x.shape[-1])
        n = len(self.columns)
        last = len(self.sizes) - 2
        outs = [col[0](h) for col in self.columns]
        for l in range(1, last + 1):
            h = torch.relu(torch.cat(outs, -1) if n > 1 else outs[0])
            width = self.sizes[l]
            outs = [
                F.linear(h[:, : (i + 1) * width], col[l].weight, col[l].bias)
                for i, col in enumerate(self.columns)
            ]
        y = torch.stack(outs, -2).reshape(*lead, n, self.sizes[-1])
        if return_hidden:
            return y, h.reshape(*lead, h.shape[-1])
        return y


class PENNet(nn.Module):
    """Progressive expert network: the columns with no gate; the newest column acts (Fig. 5 ablation).

    Args:
        obs_dim: observation size (from the env spec).
        action_dim: action size (from the env spec).
        hidden_sizes: hidden widths of every column.
        num_experts: columns to start with.
        squash: ``tanh`` | ``clamp`` | ``none`` (see :mod:`mope.modules.squash`).
        zero_init_output: every column's output layer starts at exactly 0 (the paper's θ_0 = 0, the
            default); ``False`` keeps PyTorch's default initialisation there, as the MLP baselines have;
            ``"later"``: column 0 keeps the default init and every later column starts at 0.
    """

    out_keys = ("action",)

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256),
        num_experts: int = 1,
        squash: str = "tanh",
        zero_init_output: bool | str = True,
    ) -> None:
        super().__init__()
        self.columns = ProgressiveColumns(obs_dim, action_dim, hidden_sizes, num_experts, zero_init_output)
        self.squash_name = squash
        self._squash = get_squash(squash)

    @property
    def num_experts(self) -> int:
        return self.columns.num_experts

    def add_expert(self) -> int:
        """Adds a column; returns its index."""
        return self.columns.add_expert()

    def freeze(self) -> None:
        """Freezes every existing column."""
        self.columns.freeze()

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self._squash(self.columns(observation)[..., -1, :])
