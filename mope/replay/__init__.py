"""Replay for continual learning: per-task buffers, a reservoir history, and batch mixing."""

from mope.replay.buffers import (
    ContinualReplay,
    DataSource,
    MixedSource,
    UnionSource,
    make_reservoir_buffer,
    make_task_buffer,
)
from mope.replay.reservoir import ReservoirWriter

__all__ = [
    "ContinualReplay",
    "DataSource",
    "MixedSource",
    "ReservoirWriter",
    "UnionSource",
    "make_reservoir_buffer",
    "make_task_buffer",
]
