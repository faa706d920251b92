"""Replay: the reservoir writer keeps a uniform sample; mixing follows the configured ratio."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from scipy import stats
from tensordict import TensorDict

from mope.config import ConfigError, compose
from mope.replay import (
    ContinualReplay,
    MixedSource,
    ReservoirWriter,
    UnionSource,
    make_reservoir_buffer,
    make_task_buffer,
)


def _items(start: int, stop: int) -> TensorDict:
    n = stop - start
    return TensorDict({"item": torch.arange(start, stop), "observation": torch.zeros(n, 3)}, [n])


def _task(n: int, value: float) -> TensorDict:
    return TensorDict({"observation": torch.full((n, 3), value), "action": torch.zeros(n, 2)}, [n])


def test_reservoir_keeps_a_uniform_sample_chi_square():
    """Inclusion counts of 200 stream items over 600 reservoirs of 20: uniform (chi-square)."""
    n_items, capacity, repeats = 200, 20, 600
    sizes = [1, 7, 12, 30, 50, 100]  # crosses capacity inside one extend, and a single add
    starts = np.cumsum([0, *sizes[:-1]])
    chunks = [_items(int(a), int(a) + n) for a, n in zip(starts, sizes)]
    assert sum(sizes) == n_items
    counts = np.zeros(n_items, dtype=np.int64)
    rb = make_reservoir_buffer(capacity, seed=0)
    for _ in range(repeats):
        rb.empty()
        rb.add(chunks[0][0].copy())
        for chunk in chunks[1:]:
            rb.extend(chunk.copy())
        kept = rb.storage[:]["item"].numpy()
        assert len(kept) == capacity and len(np.unique(kept)) == capacity
        counts[kept] += 1
    expected = repeats * capacity / n_items
    _, p = stats.chisquare(counts, np.full(n_items, expected))
    assert p > 1e-3, f"reservoir inclusion is not uniform (p={p:.2g})"
    # The first items (written while filling) are not favoured over the last ones.
    assert abs(counts[:100].mean() - counts[100:].mean()) < 0.1 * expected


def test_reservoir_add_path_is_uniform_too():
    n_items, capacity, repeats = 12, 4, 400
    items = [_items(i, i + 1)[0] for i in range(n_items)]
    counts = np.zeros(n_items, dtype=np.int64)
    rb = make_reservoir_buffer(capacity, seed=1)
    for _ in range(repeats):
        rb.empty()
        for item in items:
            rb.add(item.copy())
        counts[rb.storage[:]["item"].numpy()] += 1
    _, p = stats.chisquare(counts, np.full(n_items, repeats * capacity / n_items))
    assert p > 1e-3


def test_extend_returns_slots_aligned_with_input_and_last_writer_wins():
    rb = make_reservoir_buffer(10, seed=0)
    rb.extend(_items(0, 10))
    data = _items(10, 500)
    slots = rb.writer.extend(data)  # the writer alone, so `index` is not written into `data`
    assert slots.shape == (490,) and (slots >= -1).all() and (slots < 10).all()
    stored = rb.storage[:]["item"]
    for slot in range(10):
        writers = torch.nonzero(slots == slot).squeeze(-1)
        expected = data["item"][writers[-1]] if writers.numel() else torch.tensor(slot)
        assert stored[slot] == expected
    assert rb.writer._write_count == 500


def test_reservoir_is_a_torchrl_writer_with_state():
    rb = make_reservoir_buffer(8, seed=3)
    assert isinstance(rb.writer, ReservoirWriter)
    rb.extend(_items(0, 40))
    state = rb.state_dict()
    clone = make_reservoir_buffer(8, seed=99)
    clone.extend(_items(0, 1))  # initialise the storage before loading into it
    clone.load_state_dict(state)
    assert clone.writer._write_count == 40
    assert torch.equal(clone.storage[:]["item"], rb.storage[:]["item"])
    rb.extend(_items(40, 80))
    clone.extend(_items(40, 80))
    assert torch.equal(clone.storage[:]["item"], rb.storage[:]["item"])  # same rng state carried


def test_reservoir_dumps_and_loads(tmp_path):
    rb = make_reservoir_buffer(8, seed=0)
    rb.extend(_items(0, 30))
    rb.dumps(tmp_path / "rb")
    other = make_reservoir_buffer(8, seed=0)
    other.loads(tmp_path / "rb")
    assert other.writer._write_count == 30
    assert torch.equal(other.storage[:]["item"], rb.storage[:]["item"])


def test_mixed_source_uses_the_configured_ratio():
    current = make_task_buffer(_task(100, 0.0), seed=0)
    history = make_task_buffer(_task(50, 1.0), seed=1)
    batch = MixedSource(current, history, history_ratio=0.25).sample(64)
    assert batch.batch_size == (64,) and "index" not in batch.keys()
    assert int((batch["observation"][:, 0] == 1.0).sum()) == 16
    # Without a ratio: uniform over the union, history share 50 / 150 in expectation.
    union = MixedSource(current, history, history_ratio=None, seed=0)
    share = np.mean([float((union.sample(64)["observation"][:, 0] == 1.0).float().mean()) for _ in range(200)])
    assert share == pytest.approx(1 / 3, abs=0.02)
    # No history yet: current only.
    assert (MixedSource(current, None, 0.5).sample(32)["observation"] == 0.0).all()
    with pytest.raises(ConfigError, match="history_ratio"):
        MixedSource(current, history, history_ratio=1.5)


def test_union_source_samples_in_proportion_to_sizes():
    sources = [make_task_buffer(_task(n, float(k)), seed=k) for k, n in enumerate([100, 300])]
    union = UnionSource(sources, seed=0)
    share = np.mean([float((union.sample(100)["observation"][:, 0] == 1.0).float().mean()) for _ in range(100)])
    assert share == pytest.approx(0.75, abs=0.02)


def test_continual_replay_history_is_a_subset_of_earlier_tasks_and_inputs_untouched():
    replay = ContinualReplay(history_size=60, seed=0)
    tasks = [_task(100, 0.0), _task(200, 1.0), _task(50, 2.0)]
    for t, data in enumerate(tasks[:2]):
        replay.task_buffer(t, data)
        replay.add_to_history(t)
    assert all(set(d.keys()) == {"observation", "action"} for d in tasks)
    held = replay.history.storage[:]
    assert len(held) == 60
    counts = torch.bincount(held["task_id"], minlength=2)
    assert counts.sum() == 60 and counts[1] > counts[0]  # ∝ task sizes (1:2) in expectation
    torch.testing.assert_close(held["observation"][:, 0], held["task_id"].float())
    with pytest.raises(ConfigError, match="task_buffer"):
        replay.add_to_history(5)


def test_replay_config_instantiates():
    replay = instantiate(compose(["replay=default", "seed=4"]).replay)
    assert isinstance(replay, ContinualReplay) and replay.seed == 4


def test_task_buffer_reads_a_memory_mapped_dataset_in_place(tmp_path):
    data = _task(40, 3.0).memmap(tmp_path / "data")
    buffer = make_task_buffer(data, seed=0)
    assert type(buffer.storage._storage["observation"]).__name__ == "MemoryMappedTensor"
    assert len(buffer) == 40 and (buffer.sample(8)["observation"] == 3.0).all()
    replay = ContinualReplay(history_size=16, seed=0)
    replay.task_buffer(0, data)
    replay.add_to_history(0)
    assert len(replay.history) == 16 and "task_id" in replay.history.storage[:].keys()
