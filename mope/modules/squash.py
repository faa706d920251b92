"""Action squashing shared by every policy network: actions live in [-1, 1]²."""

from __future__ import annotations

from typing import Callable

import torch

from mope.config import check_choice

#: ``tanh`` (default): smooth, a gradient everywhere, and ``tanh(0) = 0`` so a zero-initialised
#: column still acts 0. ``clamp``: identity inside [-1, 1] (linear outputs, as eq. 14 assumes),
#: but no gradient outside. ``none``: raw linear outputs (for analysis and eq. 14 tests).
SQUASHES: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "tanh": torch.tanh,
    "clamp": lambda x: x.clamp(-1.0, 1.0),
    "none": lambda x: x,
}


def get_squash(name: str, key: str = "policy.squash") -> Callable[[torch.Tensor], torch.Tensor]:
    """Returns the squashing function called ``name`` (one of :data:`SQUASHES`)."""
    return SQUASHES[check_choice(name, SQUASHES, key)]


def squash_derivative(name: str, squashed: torch.Tensor) -> torch.Tensor:
    """d squash / d pre-activation, written in terms of the squashed output."""
    if name == "tanh":
        return 1.0 - squashed.pow(2)
    if name == "clamp":
        return (squashed.abs() < 1.0).to(squashed.dtype)
    return torch.ones_like(squashed)
