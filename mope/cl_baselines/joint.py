"""Joint training: every task's data so far at once (the upper bound of the baselines)."""

from __future__ import annotations

from torch import nn

from mope.cl_baselines.base import Method
from mope.replay.buffers import DataSource, UnionSource


class Joint(Method):
    """Trains task ``i`` on the union W_0 ∪ … ∪ W_i, sampled uniformly.

    Args:
        from_scratch: re-initialise the policy before every task, so that the policy after task i
            is trained on W_0 ∪ … ∪ W_i from scratch with the task's budget (the imitation
            ceiling's "joint BC"); ``False`` continues from the previous task's weights.
        **kwargs: see :class:`~mope.cl_baselines.base.Method`.
    """

    data_attributes = ("_seen",)

    def __init__(self, from_scratch: bool = False, **kwargs) -> None:
        super().__init__(**kwargs)
        self.from_scratch = bool(from_scratch)
        self._seen: dict[int, DataSource] = {}

    def before_task(self, task_id: int, policy: nn.Module) -> nn.Module:
        if self.from_scratch and task_id > 0:
            # The loop seeds torch per task before this hook, so the re-initialisation is reproducible.
            for module in policy.modules():
                if module is not policy and hasattr(module, "reset_parameters"):
                    module.reset_parameters()
        return policy

    def train_data(self, task_id: int, current: DataSource, history: DataSource | None) -> DataSource:
        self._seen[task_id] = current
        return UnionSource([self._seen[k] for k in sorted(self._seen)], seed=self._task_seed(task_id))
