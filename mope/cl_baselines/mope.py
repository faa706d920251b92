"""MoPE (Algorithm 1): a new expert column and gate output per task, trained on W̃_i."""

from __future__ import annotations

import torch
from torch import nn

from mope.cl_baselines.losses import gate_entropy
from mope.cl_baselines.pen import PEN
from mope.config import check_choice, require
from mope.modules import least_squares_output_update, unwrap
from mope.replay.buffers import DataSource

MOPE_LOSSES = ("weighted", "mixed")


class MoPE(PEN):
    """Grows like PEN; the gate mixes every expert; old columns frozen, the gate always trains.

    Args:
        loss: ``weighted``: ``Σ_m ω_m ||h_m − y||²`` (eq. 13) | ``mixed``: ``||Σ_m ω_m h_m − y||²``
            (the authors' code).
        entropy_weight: weight of ``loss_gate_entropy`` = mean gate entropy (eqs. 16–17); > 0
            makes the gate sparser.
        least_squares: after gradient training, apply eq. 14's least-squares step to the new
            expert's output layer on ``least_squares_samples`` samples of W̃_i, then freeze.
        least_squares_samples: batch size of that step.
        ridge: its damping.
        **kwargs: see :class:`~mope.cl_baselines.pen.PEN` (``history_ratio``) and
            :class:`~mope.cl_baselines.base.Method` (``tolerance`` is Algorithm 1's Γ).
    """

    default_policy = "mope"

    data_attributes = ("_source",)

    def __init__(
        self,
        loss: str = "weighted",
        entropy_weight: float = 0.0,
        least_squares: bool = False,
        least_squares_samples: int = 4096,
        ridge: float = 1e-3,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.loss_kind = check_choice(loss, MOPE_LOSSES, "method.loss")
        self.entropy_weight = float(entropy_weight)
        self.least_squares, self.least_squares_samples, self.ridge = least_squares, int(least_squares_samples), ridge
        self._source: DataSource | None = None

    def before_task(self, task_id: int, policy: nn.Module) -> nn.Module:
        require(hasattr(unwrap(policy), "gate"), "method.policy", "MoPE mixes experts with a gate: use policy=mope")
        return super().before_task(task_id, policy)

    def train_data(self, task_id: int, current: DataSource, history: DataSource | None) -> DataSource:
        self._source = super().train_data(task_id, current, history)
        return self._source

    def loss(self, batch, output, policy) -> dict[str, torch.Tensor]:
        if self.loss_kind == "mixed":
            return super().loss(batch, output, policy)
        per_expert = self.imitation_error(output.get("expert_actions"), batch)  # [B, M]
        return {"loss_bc": (output.get("gate_weights") * per_expert).sum(-1).mean()}

    def extra_losses(self, batch, policy, output) -> dict[str, torch.Tensor]:
        if self.entropy_weight <= 0:
            return {}
        return {"loss_gate_entropy": self.entropy_weight * gate_entropy(output.get("gate_weights")).mean()}

    def after_task(self, task_id: int, policy: nn.Module, data: DataSource) -> None:
        if self.least_squares:
            batch = (self._source or data).sample(self.least_squares_samples)
            least_squares_output_update(
                unwrap(policy), batch.get("observation"), batch.get(self.target_key), ridge=self.ridge
            )
        super().after_task(task_id, policy, data)
