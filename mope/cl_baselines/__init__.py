"""Continual-learning methods on one hook interface (:class:`~mope.cl_baselines.base.Method`)."""

from __future__ import annotations

from typing import Any

from mope.cl_baselines.base import Method
from mope.cl_baselines.er import ER
from mope.cl_baselines.ewc import EWC, diagonal_fisher
from mope.cl_baselines.finetune import Finetune
from mope.cl_baselines.joint import Joint
from mope.cl_baselines.losses import IMITATION_LOSSES, gate_entropy, imitation_error
from mope.cl_baselines.mope import MoPE
from mope.cl_baselines.owl import OWL, ExpWeights
from mope.cl_baselines.pen import PEN
from mope.cl_baselines.train import fit_task, output_difference, train_until_within_tolerance
from mope.config import check_choice

#: Method classes by the name ``conf/method/<name>.yaml`` gives.
METHODS: dict[str, type[Method]] = {
    "finetune": Finetune,
    "joint": Joint,
    "er": ER,
    "ewc": EWC,
    "owl": OWL,
    "pen": PEN,
    "mope": MoPE,
}


def make_method(name: str, policy: str | None = None, **cfg: Any) -> Method:
    """Builds the continual method ``name`` with its options.

    Args:
        name: one of :data:`METHODS`.
        policy: the ``conf/policy`` network it trains (default: the method's own, e.g. ``mope``);
            kept on ``method.policy_name`` for the loop.
        **cfg: the method's keyword options (see its class).
    """
    method = METHODS[check_choice(name, METHODS, "method.name")](**cfg)
    if policy is not None:
        method.policy_name = policy
    return method


__all__ = [
    "ER",
    "EWC",
    "ExpWeights",
    "Finetune",
    "IMITATION_LOSSES",
    "Joint",
    "METHODS",
    "Method",
    "MoPE",
    "OWL",
    "PEN",
    "diagonal_fisher",
    "fit_task",
    "gate_entropy",
    "imitation_error",
    "make_method",
    "output_difference",
    "train_until_within_tolerance",
]
