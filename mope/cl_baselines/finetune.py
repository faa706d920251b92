"""Naive fine-tuning: behaviour cloning on each task's data in turn (the lower bound)."""

from __future__ import annotations

from mope.cl_baselines.base import Method


class Finetune(Method):
    """Plain BC on the current task only; every hook is the base's no-op."""
