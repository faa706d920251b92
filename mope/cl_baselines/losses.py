"""Imitation losses: the policy's action against the expert's (eq. 5) or the expert's distribution."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from mope.config import check_choice

#: ``mse``: ``||μ(s) − a_e||²`` (eq. 5). ``kl``: the expert's Gaussian ``N(action_loc,
#: action_scale²)`` against the policy: ``KL(expert || policy)`` when the policy gives a scale,
#: else the negative log-likelihood of the policy's (deterministic) action under the expert's
#: Gaussian, i.e. the cross-entropy part of the KL, which is the MSE weighted by 1/σ_e² per
#: dimension plus constants: dimensions where the expert is sure count more.
#:
#: With ``pre_tanh`` (the default; ``mope.experts.datasets`` stores the expert's TanhNormal by its
#: pre-tanh ``loc``/``scale``) both sides are compared before the tanh: ``atanh(action)`` for the
#: policy. The KL is unchanged by the shared tanh; the NLL of a deterministic action *after* the
#: tanh would carry a Jacobian term that is unbounded below at ±1, hence the pre-tanh space.
IMITATION_LOSSES = ("mse", "kl")


_TANH_EPS = 1e-6


def _match(target: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    # Per-expert actions [B, M, A] against [B, A] targets.
    while target.dim() < action.dim():
        target = target.unsqueeze(-2)
    return target


def imitation_error(
    action: torch.Tensor,
    batch: TensorDictBase,
    kind: str = "mse",
    target_key: str = "action",
    scale: torch.Tensor | None = None,
    min_scale: float = 1e-3,
    pre_tanh: bool = True,
) -> torch.Tensor:
    """Per-sample imitation loss, summed over the action dimension.

    Args:
        action: the policy's actions ``[B, A]``, or ``[B, M, A]`` for one per expert.
        batch: the training batch: ``target_key`` (``mse``) or ``action_loc`` and
            ``action_scale`` (``kl``), each ``[B, A]``.
        kind: ``mse`` | ``kl`` (see :data:`IMITATION_LOSSES`).
        target_key: the expert action's key for ``mse``.
        scale: the policy's Gaussian scale, same shape as ``action``, when it has one.
        min_scale: floor on scales, so a near-deterministic expert gives a finite loss.
        pre_tanh: ``action_loc``/``action_scale`` (and ``scale``) describe the Gaussian before a
            tanh; ``action`` is the squashed action and is compared as ``atanh(action)``.

    Returns:
        ``action.shape[:-1]`` losses (mean them for eq. 5, weight them for eq. 13).
    """
    kind = check_choice(kind, IMITATION_LOSSES, "method.imitation")
    if kind == "mse":
        return (action - _match(batch.get(target_key), action)).pow(2).sum(-1)
    if pre_tanh:
        action = torch.atanh(action.clamp(-1 + _TANH_EPS, 1 - _TANH_EPS))
    loc = _match(batch.get("action_loc"), action)
    sigma_e = _match(batch.get("action_scale"), action).clamp_min(min_scale)
    if scale is None:
        nll = (action - loc).pow(2) / (2 * sigma_e.pow(2)) + sigma_e.log() + 0.5 * math.log(2 * math.pi)
        return nll.sum(-1)
    sigma_p = scale.clamp_min(min_scale)
    kl = (sigma_p / sigma_e).log() + (sigma_e.pow(2) + (loc - action).pow(2)) / (2 * sigma_p.pow(2)) - 0.5
    return kl.sum(-1)


def gate_entropy(weights: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Per-sample entropy ``−Σ w log w`` of gate weights (eq. 16), ``weights.shape[:-1]``."""
    return -(weights * (weights + eps).log()).sum(-1)
