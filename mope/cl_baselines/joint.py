"""Joint training: every task's data so far at once (the upper bound of the baselines)."""

from __future__ import annotations

from mope.cl_baselines.base import Method
from mope.replay.buffers import DataSource, UnionSource


class Joint(Method):
    """Trains task ``i`` on the union W_0 ∪ … ∪ W_i, sampled uniformly.

    Args:
        seed: seeds the split of each batch across tasks (``None``: the global RNG).
        **kwargs: see :class:`~mope.cl_baselines.base.Method`.
    """

    data_attributes = ("_seen",)

    def __init__(self, seed: int | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.seed = seed
        self._seen: dict[int, DataSource] = {}

    def train_data(self, task_id: int, current: DataSource, history: DataSource | None) -> DataSource:
        self._seen[task_id] = current
        return UnionSource([self._seen[k] for k in sorted(self._seen)], seed=self._task_seed(task_id))
