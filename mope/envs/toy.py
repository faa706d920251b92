"""A tiny "drive to the target" task with a known optimal return, for fast tests of the learners.

The car sits at signed distance ``d`` from its target on a line. Each step it moves by
``max_move · a`` (``a`` in [-1, 1]) and pays ``|d|`` after the move; reaching ``|d| <= tolerance``
ends the episode with ``success_reward`` (success), leaving ``|d| > road_half_width`` ends it with
``-out_of_road_penalty`` (out of road), and ``horizon`` steps end it by time-out. The optimal policy
drives straight at the target (:func:`optimal_return`). It produces the same outcome keys as the
driving backends (``success``, ``crash``, ``out_of_road``, ``timeout``), so the SAC trainer, the
evaluation and the dataset writer run on it unchanged.

The observation is ``[d, 1 - |d|, 0, ...]`` padded to ``obs_dim`` so that tests can vary its size.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, RewardSum, StepCounter, TransformedEnv

from mope.envs.layout import OUTCOME_KEYS


@dataclass(frozen=True)
class ToyParams:
    """The toy task's constants (``conf/env/toy.yaml``)."""

    obs_dim: int = 4
    horizon: int = 10
    max_move: float = 0.5
    tolerance: float = 0.05
    road_half_width: float = 1.5
    start_range: float = 1.0
    success_reward: float = 1.0
    out_of_road_penalty: float = 1.0


class DriveToTargetEnv(EnvBase):
    """The 1-D drive-to-target task as a TorchRL env (unbatched).

    Args:
        params: the task constants.
        split: ``train`` or ``eval``; the two splits draw start positions from disjoint seed
            streams (eval seeds are offset by a large constant), as the driving scenarios do.
        device: output device.
    """

    _EVAL_SEED_OFFSET = 1_000_003

    def __init__(self, params: ToyParams = ToyParams(), split: str = "train", device: str = "cpu"):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.params = params
        self.split = split
        self._rng = torch.Generator().manual_seed(0)
        self._d = torch.zeros(())
        self._t = 0
        self.observation_spec = Composite(
            observation=Unbounded(shape=(params.obs_dim,), dtype=torch.float32, device=device),
            **{k: Bounded(0, 1, shape=(), dtype=torch.bool, device=device) for k in OUTCOME_KEYS},
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(1,), dtype=torch.float32, device=device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=device)
        self.done_spec = Composite(
            {k: Bounded(0, 1, shape=(1,), dtype=torch.bool, device=device) for k in ("done", "terminated", "truncated")}
        )

    def _obs(self) -> torch.Tensor:
        obs = torch.zeros(self.params.obs_dim)
        obs[0] = self._d
        if self.params.obs_dim > 1:
            obs[1] = 1.0 - self._d.abs()
        return obs

    def _flags(self, success=False, crash=False, out_of_road=False, timeout=False) -> dict:
        return {k: torch.tensor(v, dtype=torch.bool) for k, v in
                zip(OUTCOME_KEYS, (success, crash, out_of_road, timeout))}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        p = self.params
        self._d = (torch.rand((), generator=self._rng) * 2 - 1) * p.start_range
        self._t = 0
        false = torch.zeros(1, dtype=torch.bool)
        return TensorDict(observation=self._obs(), done=false, terminated=false.clone(), truncated=false.clone(),
                          **self._flags(), batch_size=[])

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        p = self.params
        a = tensordict.get("action").reshape(-1)[0].clamp(-1.0, 1.0)
        self._d = self._d + p.max_move * a
        self._t += 1
        dist = self._d.abs()
        success = bool(dist <= p.tolerance)
        out_of_road = bool(dist > p.road_half_width)
        timeout = self._t >= p.horizon and not (success or out_of_road)
        reward = -float(dist) + (p.success_reward if success else 0.0) - (p.out_of_road_penalty if out_of_road else 0.0)
        terminated = success or out_of_road
        return TensorDict(
            observation=self._obs(),
            reward=torch.tensor([reward], dtype=torch.float32),
            done=torch.tensor([terminated or timeout]),
            terminated=torch.tensor([terminated]),
            truncated=torch.tensor([timeout]),
            **self._flags(success=success, out_of_road=out_of_road, timeout=timeout),
            batch_size=[],
        )

    def _set_seed(self, seed: int | None) -> None:
        seed = 0 if seed is None else int(seed)
        self._rng.manual_seed(seed + (self._EVAL_SEED_OFFSET if self.split == "eval" else 0))


def optimal_return(d0: float, params: ToyParams = ToyParams()) -> float:
    """The return of driving straight at the target from distance ``d0`` (the optimum)."""
    d, total = abs(float(d0)), 0.0
    for _ in range(params.horizon):
        d = max(d - params.max_move, 0.0)
        total -= d
        if d <= params.tolerance:
            return total + params.success_reward
    return total


def expected_optimal_return(params: ToyParams = ToyParams(), n: int = 20001) -> float:
    """The optimal return averaged over uniform start positions (numerical quadrature)."""
    grid = torch.linspace(-params.start_range, params.start_range, n)
    return float(sum(optimal_return(float(d), params) for d in grid) / n)


@dataclass
class ToyEnvFactory:
    """Picklable factory of the toy env, with the same wrappers as the driving envs."""

    params: dict
    split: str = "train"
    seed: int | None = None
    device: str = "cpu"

    def __call__(self) -> TransformedEnv:
        env = TransformedEnv(DriveToTargetEnv(ToyParams(**self.params), split=self.split, device=self.device),
                             StepCounter())
        env.append_transform(RewardSum())
        if self.seed is not None:
            env.set_seed(self.seed)
        return env


class ToyGymEnv(gym.Env):
    """The toy task as a gymnasium env, so closed-loop evaluation (:mod:`mope.eval`) runs on it too
    (``env=toy stage=continual``). Episode ``k`` (``reset(options={"scenario_seed": k})``) starts
    where :class:`DriveToTargetEnv` seeded with ``k`` starts; the info carries the outcome keys and a
    ``route_completion`` (the fraction of the start distance covered)."""

    metadata = {"render_modes": []}

    def __init__(self, params: ToyParams = ToyParams(), split: str = "train"):
        self.env = DriveToTargetEnv(params, split=split)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(params.obs_dim,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._d0 = 1.0

    def _info(self, td: TensorDictBase) -> dict:
        info = {k: np.bool_(bool(td.get(k))) for k in OUTCOME_KEYS}
        d = float(self.env._d.abs())
        info["route_completion"] = np.float32(1.0 if info["success"] else max(0.0, 1.0 - d / max(self._d0, 1e-6)))
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        k = (options or {}).get("scenario_seed", seed)
        self.env._set_seed(None if k is None else int(k))
        td = self.env._reset()
        self._d0 = float(self.env._d.abs())
        return td.get("observation").numpy(), self._info(td)

    def step(self, action):
        td = self.env._step(TensorDict(action=torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(1),
                                       batch_size=[]))
        return (td.get("observation").numpy(), float(td.get("reward")), bool(td.get("terminated")),
                bool(td.get("truncated")), self._info(td))
