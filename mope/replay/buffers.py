"""Per-task buffers, the reservoir history of earlier tasks, and samplers that mix them.

A *data source* is anything with ``sample(batch_size) -> TensorDict``: a TorchRL
``TensorDictReplayBuffer`` is one, and so are :class:`MixedSource` and :class:`UnionSource`.
Methods return a data source from their ``train_data`` hook; ``fit_task`` samples from it.

Dataset contract (what the expert-data stage writes): ``observation`` ``[N, obs_dim]``,
``action`` ``[N, action_dim]`` (the expert's deterministic action, the imitation target), optionally
``action_loc`` / ``action_scale`` (the expert's pre-tanh Gaussian, for the KL loss); other keys
ride along. This is what ``mope.experts.datasets`` writes.
"""

from __future__ import annotations

from typing import Protocol, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter

from mope.config import require
from mope.replay.reservoir import ReservoirWriter

#: Keys that buffers add when sampling and that a mixed batch drops (they index different storages).
_BUFFER_KEYS = ("index",)


class DataSource(Protocol):
    """Anything ``fit_task`` can draw training batches from."""

    def sample(self, batch_size: int) -> TensorDictBase: ...


def _generator(seed: int | None) -> torch.Generator | None:
    return None if seed is None else torch.Generator().manual_seed(int(seed))


def make_task_buffer(
    data: TensorDictBase, seed: int | None = None, device: str | torch.device | None = None
) -> TensorDictReplayBuffer:
    """A read-only buffer over one task's data W_i, sampled uniformly with replacement.

    The buffer's storage *is* ``data`` (a shallow copy): a memory-mapped expert dataset stays on
    disk and nothing is copied, unless ``device`` asks to move it.

    Args:
        data: the task's transitions, batch dims ``[N]`` (not modified).
        seed: seeds the buffer's own generator (``None``: the global torch RNG).
        device: where to keep the data (``None``: where it already is).
    """
    require(
        data.batch_dims == 1 and len(data) > 0, "data", f"expected a non-empty [N] TensorDict, got {data.batch_size}"
    )
    stored = data.copy() if device is None else data.to(device)
    return TensorDictReplayBuffer(
        storage=TensorStorage(stored, device=stored.device or "cpu"),
        writer=ImmutableDatasetWriter(),
        generator=_generator(seed),
    )


def make_reservoir_buffer(
    capacity: int, seed: int | None = None, device: str | torch.device = "cpu"
) -> TensorDictReplayBuffer:
    """A buffer keeping a uniform reservoir sample of at most ``capacity`` items ever written."""
    require(capacity > 0, "replay.history_size", f"must be positive, got {capacity}")
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity, device=device),
        writer=ReservoirWriter(),
        generator=_generator(seed),
    )


def _clean(batch: TensorDictBase) -> TensorDictBase:
    return batch.exclude(*_BUFFER_KEYS)


class MixedSource:
    """Draws each batch from the current task and the history with a fixed or data-given ratio.

    Args:
        current: the current task's buffer W_i.
        history: the reservoir subset of W_0 … W_{i-1} (``None`` or empty: current only).
        history_ratio: the fraction of every batch drawn from the history. ``None`` samples
            uniformly from the union W_i ∪ subset (Algorithm 1's W̃_i), i.e. the history share is
            ``len(history) / (len(current) + len(history))`` in expectation.
        seed: seeds the draw of the per-batch split when ``history_ratio`` is ``None``.
    """

    def __init__(
        self,
        current: TensorDictReplayBuffer,
        history: TensorDictReplayBuffer | None = None,
        history_ratio: float | None = None,
        seed: int | None = None,
    ) -> None:
        require(
            history_ratio is None or 0.0 <= history_ratio <= 1.0,
            "method.history_ratio",
            f"must be null (sample the union) or in [0, 1], got {history_ratio}",
        )
        self.current, self.history, self.history_ratio = current, history, history_ratio
        self._rng = _generator(seed)

    def __len__(self) -> int:
        return len(self.current) + (len(self.history) if self.history is not None else 0)

    def history_count(self, batch_size: int) -> int:
        """How many items of the next batch come from the history."""
        n_hist = 0 if self.history is None else len(self.history)
        if n_hist == 0:
            return 0
        if self.history_ratio is not None:
            return int(round(self.history_ratio * batch_size))
        p = torch.tensor(n_hist / (n_hist + len(self.current)), dtype=torch.float64)
        return int(torch.binomial(torch.tensor(float(batch_size), dtype=torch.float64), p, generator=self._rng))

    def sample(self, batch_size: int) -> TensorDictBase:
        k = self.history_count(batch_size)
        parts = []
        if batch_size - k:
            parts.append(_clean(self.current.sample(batch_size - k)))
        if k:
            parts.append(_clean(self.history.sample(k)))
        return torch.cat(parts, 0) if len(parts) > 1 else parts[0]


class UnionSource:
    """Samples uniformly from the union of several buffers (joint training's data).

    Args:
        sources: buffers of equal keys.
        seed: seeds the split of every batch across buffers.
    """

    def __init__(self, sources: Sequence[TensorDictReplayBuffer], seed: int | None = None) -> None:
        require(len(sources) > 0, "sources", "give at least one buffer")
        self.sources = list(sources)
        self._rng = _generator(seed)

    def __len__(self) -> int:
        return sum(len(s) for s in self.sources)

    def sample(self, batch_size: int) -> TensorDictBase:
        sizes = torch.tensor([len(s) for s in self.sources], dtype=torch.float64)
        counts = torch.bincount(
            torch.multinomial(sizes, batch_size, replacement=True, generator=self._rng),
            minlength=len(self.sources),
        )
        parts = [_clean(s.sample(int(c))) for s, c in zip(self.sources, counts) if c > 0]
        return torch.cat(parts, 0) if len(parts) > 1 else parts[0]


class ContinualReplay:
    """The replay state of a continual run: one buffer per task and the reservoir history.

    The loop calls :meth:`task_buffer` when task ``i`` starts and :meth:`add_to_history` when it
    ends, so during task ``i`` the history holds a uniform subset of W_0 … W_{i-1}.

    Args:
        history_size: reservoir capacity (Algorithm 1's historical subset size).
        seed: base seed of every buffer's generator (task ``i`` uses ``seed + 1 + i``).
        device: where the history lives and where task data is moved (``None``: task data stays
            where it is, e.g. memory-mapped on disk; the history is then on the CPU).
        history_share: ``replay.history_share``, kept for the record (methods get it as their
            ``history_ratio`` through the config).
    """

    def __init__(self, history_size: int, seed: int = 0, device: str | torch.device | None = None,
                 history_share: float | None = None) -> None:
        require(history_share is None or 0.0 <= history_share <= 1.0, "replay.history_share",
                f"must be null (sample the union) or in [0, 1], got {history_share}")
        self.seed, self.device = int(seed), device
        #: The history's share of a batch that replaying methods use (``replay.history_share``;
        #: they read it through their ``history_ratio``).
        self.history_share = history_share
        self.history = make_reservoir_buffer(history_size, seed=self.seed, device=device or "cpu")
        self.tasks: dict[int, TensorDictReplayBuffer] = {}

    def task_buffer(self, task_id: int, data: TensorDictBase) -> TensorDictReplayBuffer:
        """Stores task ``task_id``'s data (tagged with a ``task_id`` entry) and returns its buffer."""
        tagged = data.copy()
        tagged.set("task_id", torch.full(data.batch_size, task_id, dtype=torch.long, device=data.device))
        buffer = make_task_buffer(tagged, seed=self.seed + 1 + task_id, device=self.device)
        self.tasks[task_id] = buffer
        return buffer

    def add_to_history(self, task_id: int) -> None:
        """Streams task ``task_id``'s data through the reservoir."""
        require(task_id in self.tasks, "task_id", f"no buffer for task {task_id}; call task_buffer first")
        data = _clean(self.tasks[task_id][:])
        if self.device is None:
            data = data.to("cpu")
        self.history.extend(data.copy())
