"""Experience replay: each batch mixes the current task with the reservoir of earlier tasks."""

from __future__ import annotations

from mope.cl_baselines.base import Method
from mope.replay.buffers import DataSource, MixedSource


class ER(Method):
    """BC on current-task batches with a share drawn from the reservoir history.

    Args:
        history_ratio: the fraction of each batch drawn from the history (``None``: sample the
            union of the current data and the history uniformly).
        **kwargs: see :class:`~mope.cl_baselines.base.Method`.
    """

    def __init__(self, history_ratio: float | None = 0.5, **kwargs) -> None:
        super().__init__(**kwargs)
        self.history_ratio = history_ratio

    def train_data(self, task_id: int, current: DataSource, history: DataSource | None) -> DataSource:
        return MixedSource(current, history, self.history_ratio, seed=self._task_seed(task_id))
