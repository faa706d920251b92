"""An exponential moving average of parameters (Polyak averaging), shared by behaviour cloning
(``continual.ema_decay``) and the SAC experts (``expert.actor_ema``)."""

from __future__ import annotations

from typing import Iterable

import torch


class ParameterEMA:
    """The moving average of ``params``: after update ``t`` (from 0) it moves to the live values by
    ``1 - min(decay, (1 + t) / (10 + t))``, so that the first updates are not dominated by the
    starting weights.

    Args:
        params: the parameters to follow (kept as views: the average follows every optimiser step).
        decay: in (0, 1), e.g. 0.999.
    """

    def __init__(self, params: Iterable[torch.Tensor], decay: float):
        self.live = [p.detach() for p in params]
        self.avg = [p.clone() for p in self.live]
        self.decay = float(decay)
        self.updates = 0

    @torch.no_grad()
    def update(self) -> None:
        t = self.updates
        torch._foreach_lerp_(self.avg, self.live, 1.0 - min(self.decay, (1 + t) / (10 + t)))
        self.updates += 1

    @torch.no_grad()
    def copy_to(self, params: Iterable[torch.Tensor]) -> None:
        """Writes the average into ``params`` (the same shapes, in the same order)."""
        for p, avg in zip(params, self.avg, strict=True):
            p.copy_(avg)

    def state_dict(self) -> dict:
        return {"params": [t.clone() for t in self.avg], "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.avg = [t.clone() for t in state["params"]]
        self.updates = int(state["updates"])
