"""Policy networks (pure ``nn.Module``s) and the factory that wraps them as TensorDict policies.

Every network's ``forward(observation)`` returns the action (or a tuple whose first item is the
action); :func:`make_policy` wraps it in a ``TensorDictModule`` reading ``observation`` and
writing the network's ``out_keys``. The wrapper forwards attribute access to the network, so
``policy.add_expert()``, ``policy.freeze()`` and ``policy.set_head(i)`` work on the policy.

Actions are squashed into [-1, 1] by ``tanh`` by default (see :mod:`mope.modules.squash`).
"""

from __future__ import annotations

from typing import Any

from tensordict.nn import TensorDictModule
from torch import nn

from mope.config import check_choice
from mope.modules.mlp import MLPPolicyNet, MultiHeadNet
from mope.modules.mope_net import CascadeGate, Gate, MoPENet, least_squares_output_update
from mope.modules.progressive import PENNet, ProgressiveColumns

#: Network classes by the name a ``conf/policy/*.yaml`` gives.
NETWORKS: dict[str, type[nn.Module]] = {
    "mlp": MLPPolicyNet,
    "pen": PENNet,
    "mope": MoPENet,
    "owl": MultiHeadNet,
}


def as_policy(net: nn.Module, in_key: str = "observation") -> TensorDictModule:
    """Wraps a network as a TensorDict policy reading ``in_key`` and writing ``net.out_keys``."""
    return TensorDictModule(net, in_keys=[in_key], out_keys=list(net.out_keys))


def make_policy(name: str, obs_dim: int, action_dim: int, **kwargs: Any) -> TensorDictModule:
    """Builds the policy ``name`` (``mlp`` | ``pen`` | ``mope`` | ``owl``).

    Args:
        name: which network (``conf/policy/<name>.yaml``).
        obs_dim: observation size, from the env spec at run time.
        action_dim: action size, from the env spec at run time.
        **kwargs: the network's own options (hidden sizes, gate input, squash…).

    Returns:
        A ``TensorDictModule`` reading ``observation`` and writing ``action`` (MoPE also writes
        ``gate_weights`` and ``expert_actions``).
    """
    cls = NETWORKS[check_choice(name, NETWORKS, "policy.name")]
    return as_policy(cls(obs_dim, action_dim, **kwargs))


def unwrap(policy: nn.Module) -> nn.Module:
    """The network inside a policy (or the network itself)."""
    return policy.module if isinstance(policy, TensorDictModule) else policy


__all__ = [
    "NETWORKS",
    "CascadeGate",
    "Gate",
    "MLPPolicyNet",
    "MoPENet",
    "MultiHeadNet",
    "PENNet",
    "ProgressiveColumns",
    "as_policy",
    "least_squares_output_update",
    "make_policy",
    "unwrap",
]
