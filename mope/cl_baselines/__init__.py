"""The continual-learning baselines on one hook interface (:class:`~mope.cl_baselines.base.Method`).

Fine-tuning, joint training, ER, EWC, OWL and PEN (MoPE's ablation without the gate). MoPE's own
method is :mod:`mope.mope_method`; :func:`mope.methods.make_method` builds any method by name.
"""

from __future__ import annotations

from mope.cl_baselines.base import Method
from mope.cl_baselines.er import ER
from mope.cl_baselines.ewc import EWC, diagonal_fisher
from mope.cl_baselines.finetune import Finetune
from mope.cl_baselines.joint import Joint
from mope.cl_baselines.losses import IMITATION_LOSSES, gate_entropy, imitation_error
from mope.cl_baselines.owl import OWL, ExpWeights
from mope.cl_baselines.pen import PEN
from mope.cl_baselines.train import fit_task, output_difference, train_until_within_tolerance

__all__ = [
    "ER",
    "EWC",
    "ExpWeights",
    "Finetune",
    "IMITATION_LOSSES",
    "Joint",
    "Method",
    "OWL",
    "PEN",
    "diagonal_fisher",
    "fit_task",
    "gate_entropy",
    "imitation_error",
    "output_difference",
    "train_until_within_tolerance",
]
