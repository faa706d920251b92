"""OWL (Kessler et al.): per-task heads, EWC on the shared trunk, a bandit picks the head at test time.

At test time no task label is given: an exponential-weights bandit (arms = heads), updated with
each episode's return, chooses which head drives each episode (concurrent episodes, one per
``slot``, each draw their own head) — after the ``ExpWeights`` of
the public ``skezle/owl`` code (learning rate, decay, epsilon-exploration, feedback normalised by
a window of recent feedback).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from mope.cl_baselines.ewc import EWC
from mope.config import check_choice, require
from mope.modules import unwrap
from mope.replay.buffers import DataSource

HEAD_SELECTIONS = ("bandit", "oracle")


class ExpWeights:
    """Exponential weights over arms, learning from one scalar of feedback per pull.

    Args:
        num_arms: how many arms (heads).
        lr: step size of the log-weight update.
        decay: the pulled arm's log-weight is multiplied by this before each update.
        epsilon: probability of pulling a uniformly random arm instead of sampling the weights.
        window: recent feedbacks the baseline (mean) and scale (std) are taken over.
        normalize: divide the centred feedback by the window's std (scale-free returns).
        max_log_weight: log-weights are clipped to ±this. skezle/owl's update divides by
            ``exp(w)``, which explodes for an arm whose weight became very negative; the clip
            keeps every arm recoverable and ``exp`` finite.
        seed: seeds the arm draws.
    """

    def __init__(
        self,
        num_arms: int,
        lr: float = 1.0,
        decay: float = 0.9,
        epsilon: float = 0.1,
        window: int = 5,
        normalize: bool = True,
        max_log_weight: float = 10.0,
        seed: int | None = None,
    ) -> None:
        require(num_arms >= 1, "method.num_arms", "the bandit needs at least one arm")
        self.num_arms, self.lr, self.decay, self.epsilon = num_arms, lr, decay, epsilon
        self.window, self.normalize, self.max_log_weight = int(window), normalize, float(max_log_weight)
        self.log_weights = np.zeros(num_arms)
        self.feedback: list[float] = []
        self.choices: list[int] = []
        self._rng = np.random.default_rng(seed)
        self.arm = 0
        self.sample()

    @property
    def probabilities(self) -> np.ndarray:
        w = self.log_weights - self.log_weights.max()
        p = np.exp(w)
        return p / p.sum()

    def sample(self) -> int:
        """Picks (and remembers) the arm for the next pull."""
        if self._rng.uniform() < self.epsilon:
            self.arm = int(self._rng.integers(self.num_arms))
        else:
            self.arm = int(self._rng.choice(self.num_arms, p=self.probabilities))
        self.choices.append(self.arm)
        return self.arm

    def state_dict(self) -> dict:
        """The bandit as plain data (numbers, lists, an ndarray, the generator): what a checkpoint
        holds (:mod:`mope.safe_io` encodes the ndarray and the generator)."""
        return dict(vars(self))

    @classmethod
    def from_state_dict(cls, state: dict) -> "ExpWeights":
        """The bandit :meth:`state_dict` described, its draws continuing where they stopped."""
        bandit = cls.__new__(cls)
        vars(bandit).update(state)
        return bandit

    def update(self, feedback: float, arm: int | None = None) -> None:
        """Credits ``arm`` (default: the last sampled) with ``feedback`` (higher is better)."""
        self.feedback = (self.feedback + [float(feedback)])[-self.window :]
        centred = float(feedback) - float(np.mean(self.feedback))
        if self.normalize and len(self.feedback) > 1:
            centred /= float(np.std(self.feedback)) + 1e-8
        a = self.arm if arm is None else int(arm)
        self.log_weights[a] *= self.decay
        # Dividing by exp(w) gives rarely pulled (low-weight) arms larger steps, as in skezle/owl.
        self.log_weights[a] += self.lr * centred / max(float(np.exp(self.log_weights[a])), 1e-4)
        self.log_weights[a] = float(np.clip(self.log_weights[a], -self.max_log_weight, self.max_log_weight))


class OWL(EWC):
    """Multi-head policy, EWC on the trunk only, and a bandit over heads at test time.

    Args:
        bandit_lr: :class:`ExpWeights` learning rate.
        bandit_decay: :class:`ExpWeights` decay.
        bandit_epsilon: :class:`ExpWeights` exploration rate.
        bandit_window: :class:`ExpWeights` feedback window.
        seed: seeds the bandit (each evaluation stream gets ``seed + k``).
        head_selection: ``bandit`` (the method: no task label at test time) | ``oracle`` (a
            reference row, not a method: every scenario is driven by its own task's head, the
            newest head on a scenario that is not a task), so the bandit's cost shows beside it.
        **kwargs: see :class:`~mope.cl_baselines.ewc.EWC`.
    """

    default_policy = "owl"

    #: ``method.head_selection`` and ``method.bandit_*``: this run's, also under ``continual.trained_from``.
    test_time_attributes = ("head_selection", "bandit_cfg")

    def __init__(
        self,
        bandit_lr: float = 1.0,
        bandit_decay: float = 0.9,
        bandit_epsilon: float = 0.1,
        bandit_window: int = 5,
        head_selection: str = "bandit",
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.head_selection = check_choice(head_selection, HEAD_SELECTIONS, "method.head_selection")
        self._oracle_head: int | None = None
        self.bandit_cfg = dict(lr=bandit_lr, decay=bandit_decay, epsilon=bandit_epsilon, window=bandit_window)
        self.bandit: ExpWeights | None = None
        self._arms: dict[int, int] = {}  # running episode slot -> its head
        self._streams = 0

    def before_task(self, task_id: int, policy: nn.Module) -> nn.Module:
        net = unwrap(policy)
        require(hasattr(net, "add_head"), "method.policy", "OWL needs the multi-head policy (policy=owl)")
        while net.num_heads <= task_id:
            net.add_head()
        net.set_head(task_id)
        return policy

    def regularised_parameters(self, policy: nn.Module) -> dict[str, nn.Parameter]:
        """The shared trunk only: each head is trained on its own task alone."""
        return {
            k: p for k, p in unwrap(policy).named_parameters() if k.startswith("trunk.") and p.requires_grad
        }

    def begin_eval(self, policy: nn.Module, task_hint: int | None = None) -> None:
        heads = unwrap(policy).num_heads
        self._oracle_head = (heads - 1 if task_hint is None else min(int(task_hint), heads - 1)) \
            if self.head_selection == "oracle" else None
        seed = None if self.seed is None else self.seed + self._streams
        self._streams += 1
        self.bandit = ExpWeights(unwrap(policy).num_heads, seed=seed, **self.bandit_cfg)
        self._arms = {}

    def begin_episode(self, slot: int = 0) -> None:
        """Draws the head that drives the episode in ``slot``."""
        require(self.bandit is not None, "begin_episode", "call begin_eval(policy) first")
        self._arms[slot] = self.bandit.sample()

    @torch.no_grad()
    def act(self, policy, tensordict, slots=None):
        net = unwrap(policy)
        if self.bandit is None or self.bandit.num_arms != net.num_heads:
            self.begin_eval(policy)
        batched = tensordict.batch_dims > 0
        rows = list(slots) if slots is not None else [0] * (tensordict.shape[0] if batched else 1)
        for slot in dict.fromkeys(rows):
            if slot not in self._arms:
                self.begin_episode(slot)
        heads = [self._arms[slot] for slot in rows]
        if self._oracle_head is not None:
            heads = [self._oracle_head] * len(rows)
        if len(set(heads)) == 1:
            net.set_head(heads[0])
            return policy(tensordict)
        every = net.all_heads(tensordict.get("observation"))  # [n, heads, action]
        tensordict.set("action", every[torch.arange(len(heads)), torch.tensor(heads)])
        return tensordict

    def episode_info(self, slot: int = 0) -> dict:
        """``head``: the head that drove the episode in ``slot`` (the oracle's, or the bandit's draw),
        so that the report can show how fast the bandit settles on a scenario's own head."""
        if self._oracle_head is not None:
            return {"head": int(self._oracle_head)}
        return {"head": int(self._arms[slot])} if slot in self._arms else {}

    def observe_episode(self, return_: float, slot: int = 0) -> None:
        require(
            self.bandit is not None and slot in self._arms,
            "observe_episode",
            f"no running episode in slot {slot}: call begin_episode (or act) first",
        )
        self.bandit.update(return_, arm=self._arms.pop(slot))

    def after_task(self, task_id: int, policy: nn.Module, data: DataSource) -> None:
        unwrap(policy).set_head(task_id)  # the Fisher is of the task's own head
        super().after_task(task_id, policy, data)

    def state_dict(self) -> dict:
        """EWC's state plus the bandit, as plain data (``bandit``: its :meth:`ExpWeights.state_dict`)."""
        state = super().state_dict()
        if self.bandit is not None:
            state["bandit"] = self.bandit.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        state = dict(state)
        if isinstance(state.get("bandit"), dict):
            state["bandit"] = ExpWeights.from_state_dict(state["bandit"])
        super().load_state_dict(state)
