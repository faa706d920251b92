"""Actuator noise: the env executes a perturbed version of the action it is given.

An expert trained through noisy actuators has to drive with margin. Session 20 measured how little
the shipped MetaDrive intersection expert tolerates: a constant steering offset of +0.03 took it from
9 / 10 to 5 / 10 held-out episodes (out of road). :class:`ActuatorNoise` models a per-episode actuator
bias (drawn at every reset, constant through the episode) plus per-step Gaussian noise:

    executed = clip(action + bias + std * N(0, 1), low, high),  bias ~ N(0, bias_std^2) per episode.

It is an inverse transform, so the trajectory keeps the *commanded* action: an off-policy learner's
critic learns the value of a command under the noise, and its actor learns commands that still
succeed when perturbed (domain randomisation of the actuation). Used only by the expert trainer's
collector (``expert.actuator_noise``); evaluation and data collection drive clean actuators.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import torch
from torchrl.envs import Transform


def _per_dim(value: float | Sequence[float], dims: int, name: str) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=torch.float32).reshape(-1)
    if t.numel() == 1:
        t = t.expand(dims).clone()
    if t.numel() != dims or bool((t < 0).any()):
        raise ValueError(f"{name}: give one number >= 0 or {dims} of them (one per action dimension); got {value!r}")
    return t


class ActuatorNoise(Transform):
    """Executes ``clip(action + bias + std * noise)``; ``bias`` is redrawn at every reset.

    Args:
        std: per-step noise standard deviation, one number or one per action dimension.
        bias_std: standard deviation of the per-episode bias, one number or one per dimension.
        low, high: the action bounds the executed action is clipped to.
        seed: seeds the transform's own generator (the same seed, the same perturbations).
    """

    def __init__(self, std, bias_std, low: torch.Tensor, high: torch.Tensor, seed: int = 0):
        super().__init__(in_keys_inv=["action"], out_keys_inv=["action"])
        self.low = torch.as_tensor(low, dtype=torch.float32)
        self.high = torch.as_tensor(high, dtype=torch.float32)
        dims = int(self.low.numel())
        self.std = _per_dim(std, dims, "actuator noise std")
        self.bias_std = _per_dim(bias_std, dims, "actuator noise bias_std")
        self.generator = torch.Generator().manual_seed(int(seed))
        self.bias = torch.zeros(dims)

    def _draw(self, scale: torch.Tensor) -> torch.Tensor:
        return torch.randn(scale.shape, generator=self.generator) * scale

    def _reset(self, tensordict, tensordict_reset):
        self.bias = self._draw(self.bias_std)
        return tensordict_reset

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        noise = self._draw(self.std).to(action.device, action.dtype)
        executed = action + self.bias.to(action.device, action.dtype) + noise
        return torch.clamp(executed, self.low.to(action.device), self.high.to(action.device))


@dataclass
class ActuatorNoiseFactory:
    """A picklable env factory: ``factory()`` with an :class:`ActuatorNoise` appended."""

    factory: Any
    std: Any = 0.0
    bias_std: Any = 0.0
    seed: int = 0

    def __call__(self):
        env = self.factory()
        spec = env.action_spec
        env.append_transform(ActuatorNoise(self.std, self.bias_std, spec.space.low, spec.space.high, seed=self.seed))
        return env
