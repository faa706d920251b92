"""Joint training: every task's data so far at once (the upper bound of the baselines)."""

from __future__ import annotations

from torch import nn

from mope.cl_baselines.base import Method
from mope.config import require
from mope.replay.buffers import DataSource, UnionSource


class Joint(Method):
    """Trains task ``i`` on the union W_0 ∪ … ∪ W_i, sampled uniformly.

    Args:
        from_scratch: re-initialise the policy before every task, so that the policy after task i
            is trained on W_0 ∪ … ∪ W_i from scratch with the task's budget (the imitation
            ceiling's "joint BC"); ``False`` continues from the previous task's weights.
        scale_steps: train task ``i`` for ``(i + 1) × continual.steps_per_task`` steps, i.e. in
            proportion to the union's size, so that every dataset gets as many passes as one task
            alone does (measured on MetaDrive, session 22: with a fixed budget the joint policy's
            held-out action error is 2–6 × one-task BC's on every scenario: it under-fits; session
            23: 3 × the steps cut it about threefold). ``conf/method/joint.yaml`` turns it on.
        **kwargs: see :class:`~mope.cl_baselines.base.Method`.
    """

    data_attributes = ("_seen",)

    def __init__(self, from_scratch: bool = False, scale_steps: bool = False, **kwargs) -> None:
        super().__init__(**kwargs)
        require(isinstance(from_scratch, bool), "method.from_scratch", f"got {from_scratch!r}; use true or false")
        require(isinstance(scale_steps, bool), "method.scale_steps", f"got {scale_steps!r}; use true or false")
        self.from_scratch, self.scale_steps = from_scratch, scale_steps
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

    def task_steps(self, task_id: int, steps: int) -> int:
        return int(steps) * (len(self._seen) if self.scale_steps else 1)
