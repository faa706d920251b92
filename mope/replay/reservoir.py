"""A reservoir-sampling writer for TorchRL replay buffers (TorchRL ships none)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import torch
from tensordict import is_tensor_collection
from torchrl.data.replay_buffers.writers import Writer


class ReservoirWriter(Writer):
    """Keeps a uniform random sample of everything ever written (Vitter's algorithm R).

    Item ``n`` (0-based, counted over the buffer's whole life) fills slot ``n`` while the storage
    has room; beyond capacity ``C`` it replaces a uniformly random slot with probability
    ``C / (n + 1)`` and is dropped otherwise. After any number of writes every item seen is in
    the storage with the same probability. Random draws use the buffer's generator (the
    ``generator`` argument of the replay buffer) when one is set.

    ``add``/``extend`` return the slot each item went to, ``-1`` for a dropped item, aligned with
    the input (so ``TensorDictReplayBuffer`` can write ``index`` back into the data). The write
    count is a plain integer: share the buffer across processes with a RoundRobin writer instead.
    """

    def __init__(self) -> None:
        super().__init__()
        self._write_count = 0

    def _capacity(self, data: Any, batched: bool) -> int:
        if batched:
            return self._storage._max_size_along_dim0(batched_data=data)
        return self._storage._max_size_along_dim0(single_data=data)

    def _slots(self, start: int, count: int, capacity: int) -> torch.Tensor:
        """Slot per item ``start … start+count-1``; -1 where the item is dropped."""
        n = torch.arange(start, start + count, dtype=torch.float64)
        u = torch.rand(count, dtype=torch.float64, generator=self._rng)
        slots = torch.floor(u * (n + 1)).long()
        slots[slots >= capacity] = -1
        filling = n < capacity
        slots[filling] = n[filling].long()
        return slots

    def add(self, data: Any) -> int:
        capacity = self._capacity(data, batched=False)
        slot = int(self._slots(self._write_count, 1, capacity)[0])
        self._write_count += 1
        if slot >= 0:
            self._storage.set(slot, data)
        return slot

    def extend(self, data: Sequence) -> torch.Tensor:
        count = len(data)
        if count == 0:
            raise RuntimeError("ReservoirWriter.extend got no elements")
        capacity = self._capacity(data, batched=True)
        slots = self._slots(self._write_count, count, capacity)
        self._write_count += count
        # Within one batch a later item that lands on the same slot overwrites an earlier one:
        # keep only the last writer of each slot, so the result equals writing one by one.
        kept = torch.nonzero(slots >= 0).squeeze(-1)
        if kept.numel():
            uniq, inverse = torch.unique(slots[kept], return_inverse=True)
            last = torch.full((uniq.numel(),), -1, dtype=torch.long)
            last.scatter_reduce_(0, inverse, kept, reduce="amax")
            overwritten = torch.ones(count, dtype=torch.bool)
            overwritten[last] = False
            slots[overwritten & (slots >= 0)] = -1
            src = last if is_tensor_collection(data) or isinstance(data, torch.Tensor) else last.tolist()
            self._storage.set(uniq, _take(data, src))
        device = getattr(data, "device", None) or "cpu"
        return slots.to(device)

    def _empty(self, empty_write_count: bool = True) -> None:
        if empty_write_count:
            self._write_count = 0

    def state_dict(self) -> dict[str, Any]:
        return {"_write_count": self._write_count}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._write_count = int(state_dict["_write_count"])

    def dumps(self, path) -> None:
        path = Path(path).absolute()
        path.mkdir(exist_ok=True)
        with open(path / "metadata.json", "w") as file:
            json.dump(self.state_dict(), file)

    def loads(self, path) -> None:
        with open(Path(path).absolute() / "metadata.json") as file:
            self.load_state_dict(json.load(file))

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(write_count={self._write_count})"


def _take(data: Any, index) -> Any:
    if isinstance(index, list):
        return [data[i] for i in index]
    return data[index]
