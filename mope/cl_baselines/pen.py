"""PEN: progressive columns without a gate (the paper's ablation): one new column per task."""

from __future__ import annotations

from torch import nn

from mope.cl_baselines.base import Method
from mope.config import require
from mope.modules import unwrap
from mope.replay.buffers import DataSource, MixedSource


class PEN(Method):
    """Adds a column per task (old ones frozen, laterals into the new one); the newest acts.

    Trains on W̃_i = W_i ∪ the reservoir history, like MoPE, so the ablation isolates the gate.

    Args:
        history_ratio: the history's share of each batch (``None``: sample the union uniformly);
            the config sets it from ``replay.history_share``, shared with ER and MoPE.
        **kwargs: see :class:`~mope.cl_baselines.base.Method`.
    """

    default_policy = "pen"

    def __init__(self, history_ratio: float | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.history_ratio = history_ratio

    def before_task(self, task_id: int, policy: nn.Module) -> nn.Module:
        net = unwrap(policy)
        require(
            hasattr(net, "add_expert"),
            "method.policy",
            f"{type(self).__name__} grows the policy: use policy=pen or policy=mope",
        )
        if task_id > 0:
            net.freeze()
            while net.num_experts <= task_id:
                net.add_expert()
        return policy

    def train_data(self, task_id: int, current: DataSource, history: DataSource | None) -> DataSource:
        return MixedSource(current, history, self.history_ratio, seed=self._task_seed(task_id))

    def after_task(self, task_id: int, policy: nn.Module, data: DataSource) -> None:
        unwrap(policy).freeze()
