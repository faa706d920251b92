"""Elastic weight consolidation: a diagonal-Fisher penalty that anchors weights to earlier tasks."""

from __future__ import annotations

import torch
from torch import nn
from torch.func import functional_call, jacrev, vmap

from mope.cl_baselines.base import Method
from mope.config import ConfigError, check_choice
from mope.modules import unwrap
from mope.replay.buffers import DataSource


def _action_of(out):
    return out[0] if isinstance(out, tuple) else out


@torch.no_grad()  # torch.func's jacobians ignore an outer no_grad; it keeps other params out of the graph
def diagonal_fisher(
    net: nn.Module,
    observation: torch.Tensor,
    params: dict[str, torch.Tensor],
    sigma: float = 1.0,
    max_chunk_elements: int = 2**24,
) -> dict[str, torch.Tensor]:
    """Diagonal Fisher of the Gaussian policy likelihood ``N(a; μ_θ(s), σ² I)``.

    For that likelihood the Fisher is exact without sampling actions:
    ``F = E_s[Σ_d (∂μ_d/∂θ)²] / σ²`` (per-sample Jacobians, squared, averaged).

    Args:
        net: the policy network; ``net(obs)`` returns the action (or a tuple starting with it).
        observation: ``[N, obs_dim]`` states of the task.
        params: the named parameters to compute it for (others stay as they are in ``net``).
        sigma: the policy's standard deviation (a fixed scale: it only rescales the penalty).
        max_chunk_elements: bound on ``chunk × parameters`` held at once.

    Returns:
        One tensor per name, shaped like the parameter.
    """
    detached = {k: v.detach() for k, v in params.items()}
    n_params = sum(v.numel() for v in detached.values())
    action_dim = _action_of(net(observation[:1])).shape[-1]
    chunk = max(1, max_chunk_elements // max(1, n_params * action_dim))

    def mu(p, obs):
        return _action_of(functional_call(net, p, (obs.unsqueeze(0),))).squeeze(0)

    per_sample = vmap(jacrev(mu), in_dims=(None, 0))
    fisher = {k: torch.zeros_like(v) for k, v in detached.items()}
    for start in range(0, len(observation), chunk):
        jac = per_sample(detached, observation[start : start + chunk])
        for k, j in jac.items():
            fisher[k] += j.pow(2).sum(dim=(0, 1))
    return {k: f / (len(observation) * sigma**2) for k, f in fisher.items()}


class EWC(Method):
    """BC on the current task plus ``loss_ewc = λ/2 Σ_k Σ_i F_k,i (θ_i − θ*_k,i)²``.

    Args:
        ewc_lambda: penalty weight λ.
        fisher_samples: states of each finished task the Fisher is averaged over.
        sigma: the Gaussian policy's fixed standard deviation in the likelihood.
        mode: ``separate`` (one penalty per earlier task, Kirkpatrick et al.) | ``online``
            (one running Fisher ``γ F + F_new`` anchored at the latest weights).
        gamma: the online decay.
        fisher_floor: each diagonal Fisher entry is raised to at least ``fisher_floor × mean(F)``
            (0: the plain diagonal Fisher). A ReLU unit that is inactive on every state of a task
            has zero Fisher on its incoming weights, so the plain penalty leaves it free; the new
            task then trains those units until they switch on in the old task's states and change
            its actions there (measured on highway-env: docs/results.md, "Why EWC forgets"). The
            floor turns the penalty into an L2 anchor of weight ``λ · fisher_floor · mean(F)`` in
            those directions.
        **kwargs: see :class:`~mope.cl_baselines.base.Method`.
    """

    def __init__(
        self,
        ewc_lambda: float = 1e5,
        fisher_samples: int = 1024,
        sigma: float = 1.0,
        mode: str = "separate",
        gamma: float = 1.0,
        fisher_floor: float = 0.0,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.ewc_lambda, self.fisher_samples, self.sigma = float(ewc_lambda), int(fisher_samples), float(sigma)
        self.mode = check_choice(mode, ("separate", "online"), "method.mode")
        self.gamma = float(gamma)
        self.fisher_floor = float(fisher_floor)
        if self.fisher_floor < 0:
            raise ConfigError(f"method.fisher_floor={fisher_floor}: must be >= 0 (a fraction of the mean Fisher)")
        #: (Fisher, anchor) per consolidated task (one entry in ``online`` mode).
        self.consolidated: list[tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]] = []

    def regularised_parameters(self, policy: nn.Module) -> dict[str, nn.Parameter]:
        """The parameters the penalty anchors: every trainable one."""
        return {k: p for k, p in unwrap(policy).named_parameters() if p.requires_grad}

    def extra_losses(self, batch, policy, output) -> dict[str, torch.Tensor]:
        params = self.regularised_parameters(policy)
        if not self.consolidated:
            device = next(iter(params.values())).device
            return {"loss_ewc": torch.zeros((), device=device)}
        penalty = sum(
            (fisher[k] * (params[k] - anchor[k]).pow(2)).sum()
            for fisher, anchor in self.consolidated
            for k in fisher
        )
        return {"loss_ewc": 0.5 * self.ewc_lambda * penalty}

    def after_task(self, task_id: int, policy: nn.Module, data: DataSource) -> None:
        params = self.regularised_parameters(policy)
        observation = data.sample(self.fisher_samples).get("observation")
        fisher = diagonal_fisher(unwrap(policy), observation, params, self.sigma)
        if self.fisher_floor > 0:
            mean = sum(float(f.sum()) for f in fisher.values()) / sum(f.numel() for f in fisher.values())
            fisher = {k: f.clamp_min(self.fisher_floor * mean) for k, f in fisher.items()}
        anchor = {k: p.detach().clone() for k, p in params.items()}
        if self.mode == "online" and self.consolidated:
            old, _ = self.consolidated[0]
            fisher = {k: self.gamma * old[k] + fisher[k] for k in fisher}
            self.consolidated = []
        self.consolidated.append((fisher, anchor))
