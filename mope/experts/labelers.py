"""SAC experts as actors and as labelers of states.

:class:`ExpertActor` drives with one expert's deterministic action (expert evaluation and selection,
the benchmarks). A labeler gives dataset rows for states: :class:`Labeler` with one expert,
:class:`RoutedLabeler` with the expert of each state's route segment (the case-generalization
labeler, which ``stage=expert_eval expert_eval.policy=routed`` also evaluates); both also drive as
an :class:`~mope.eval.Actor`. :class:`ScriptedLabeler` is the backend's privileged scripted driver
with a gap-acceptance rule (MetaDrive): its labels are computed online, in the simulator, at every
state the policy visits (:class:`ScriptedAction`, DAgger's labels), not from the observation
afterwards. :func:`shipped_paths` finds the shipped experts of the scenario kinds. :func:`aggregate`
labels the states of episodes into a dataset (case generalization's W_k).

A library module: the stages that use it (:mod:`mope.case_generalization`,
:mod:`mope.experts.evaluate`) import it, never the other way round.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from mope.config import ConfigError
from mope.envs.layout import SPEED
from mope.envs.scenarios import KINDS
from mope.envs.yielding import GapAcceptance
from mope.eval import EpisodeResult
from mope.experts.checkpoint import load_policy

#: ``source`` values of an aggregated dataset's rows: a state the policy visited, one the labeler visited.
POLICY_STATE, LABELER_STATE = 0, 1


class ExpertActor:
    """The expert's deterministic (mean) action for a batch of observations.

    Args:
        actor: the SAC actor of a ``policy.pt`` (:func:`mope.experts.checkpoint.load_policy`).
    """

    def __init__(self, actor: nn.Module):
        from mope.experts.sac import ExpertPolicy

        self.net = ExpertPolicy(actor, noise_std=0.0).eval()

    @torch.no_grad()
    def act(self, obs: np.ndarray, slots: Sequence[int]) -> np.ndarray:
        """The expert's mean action for each row of ``obs``."""
        _, mean, _, _ = self.net(torch.as_tensor(obs))
        return mean.numpy()

    def begin_episode(self, slot: int) -> None:
        """Nothing to reset: the expert keeps no per-episode state."""

    def end_episode(self, slot: int, result: EpisodeResult) -> None:
        """Nothing to record."""


class Labeler(ExpertActor):
    """One expert that labels failure states (mean action and its pre-tanh Gaussian) and drives
    failure seeds itself (as an :class:`~mope.eval.Actor`: its mean action)."""

    def __init__(self, path: str | Path):
        super().__init__(load_policy(path)[0])

    @torch.no_grad()
    def label(self, observations: torch.Tensor, segments: Sequence[str | None] | None = None) -> TensorDict:
        """The dataset rows of ``observations`` ``[n, obs_dim]``: the labeler's mean ``action`` and
        ``action_loc`` / ``action_scale``, the keys of an expert dataset (``segments`` is ignored)."""
        obs = torch.as_tensor(observations, dtype=torch.float32)
        _, mean, loc, scale = self.net(obs)
        return TensorDict(observation=obs, action=mean, action_loc=loc, action_scale=scale, batch_size=[len(obs)])


class RoutedLabeler:
    """The scenario experts as one labeler: each state goes to the expert of the route segment it was
    seen on (the env's ``segment`` info, :data:`mope.envs.layout.SEGMENT_KEY`: on ``urban``,
    highway-env's layout of the seed, MetaDrive's block the ego drives on or towards).

    This is the paper's "SAC experts label the failure states" with the experts that exist: one per
    scenario kind. As an :class:`~mope.eval.Actor` it drives with the expert of the current segment.

    Args:
        paths: ``{segment kind: policy.pt}``, e.g. the shipped ``experts/<backend>/<kind>/policy.pt``.
        key: the config key the paths came from (for error messages).
    """

    def __init__(self, paths: dict[str, str | Path], key: str = "case_generalization.labeler"):
        if not paths:
            raise ConfigError(f"config key `{key}`: the mapping is empty; give one policy.pt per segment kind")
        self.key = key
        self.paths = {str(k): str(v) for k, v in paths.items()}
        self.experts = {k: ExpertActor(load_policy(v)[0]) for k, v in self.paths.items()}
        self._segment: dict[int, str | None] = {}

    def _expert(self, segment: str | None) -> ExpertActor:
        if segment not in self.experts:
            raise ConfigError(f"config key `{self.key}`: no expert for segment {segment!r} (experts for "
                              f"{sorted(self.experts)}); add one, or use a single policy.pt for every state")
        return self.experts[segment]

    @torch.no_grad()
    def label(self, observations: torch.Tensor, segments: Sequence[str | None] | None = None) -> TensorDict:
        """As :meth:`Labeler.label`, each row labelled by the expert of its ``segments`` entry."""
        obs = torch.as_tensor(observations, dtype=torch.float32)
        if segments is None or len(segments) != len(obs):
            raise ValueError(f"a routed labeler needs one segment per observation (got "
                             f"{None if segments is None else len(segments)} for {len(obs)})")
        out = {}
        for kind in dict.fromkeys(segments):
            rows = torch.as_tensor([i for i, s in enumerate(segments) if s == kind])
            _, mean, loc, scale = self._expert(kind).net(obs[rows])
            for name, v in (("action", mean), ("action_loc", loc), ("action_scale", scale)):
                if name not in out:
                    out[name] = torch.empty(len(obs), v.shape[-1], dtype=v.dtype)
                out[name][rows] = v
        return TensorDict(observation=obs, **out, batch_size=[len(obs)])

    def observe_segment(self, slot: int, segment: str | None) -> None:
        """The env's ``segment`` info of ``slot``'s current step (the runner calls this)."""
        self._segment[slot] = segment

    @torch.no_grad()
    def act(self, obs: np.ndarray, slots: Sequence[int]) -> np.ndarray:
        """Each row's action by the expert of its slot's current segment."""
        rows = [self._expert(self._segment.get(s)).act(obs[i : i + 1], [s]) for i, s in enumerate(slots)]
        return np.concatenate(rows)

    def begin_episode(self, slot: int) -> None:
        """Forgets ``slot``'s segment (the new episode's first step reports it)."""
        self._segment.pop(slot, None)

    def end_episode(self, slot: int, result: EpisodeResult) -> None:
        """Nothing to record."""


class ScriptedAction:
    """What the backend's scripted driver would do in the simulator's current state, with ``rule``:
    ``env.unwrapped.scripted_action(gap_acceptance=rule)``. Picklable, so that an evaluation worker
    computes it where the simulator lives (``EpisodeRunner.run(privileged_label=...)``).

    The driver reads the live simulator (every vehicle's route, the ego's navigation) and keeps a
    little state of its own per episode (MetaDrive's IDM lane-change timer and PID integrators), built
    at its first call of the episode; it does not move the simulator, so asking it in every state of
    another actor's episode leaves that episode as it was (``tests/test_case_generalization.py``).
    """

    def __init__(self, rule: GapAcceptance | None):
        self.rule = rule

    def __call__(self, env) -> np.ndarray:
        return np.asarray(env.unwrapped.scripted_action(gap_acceptance=self.rule), dtype=np.float32)


class ScriptedLabeler:
    """The privileged scripted driver as case generalization's labeler
    (``case_generalization.labeler=scripted``, its rule in ``case_generalization.gap_acceptance``).

    Unlike the SAC labelers it cannot label an observation after the fact: it needs the simulator. So
    the runner computes its action online (:attr:`privileged`) at every state of the policy's probe
    episodes (the labels of the failure states, as DAgger takes them) and of its own drives on the
    failure seeds, where, as an :class:`~mope.eval.Actor`, it drives with exactly those labels.

    A deterministic driver has no Gaussian: :meth:`label` stores ``action_loc = atanh(action)``
    (the action clipped to ±(1 − 1e-4)) and a constant ``action_scale`` of :attr:`SCALE`, so the
    ``kl`` imitation loss sees a narrow Gaussian around the label (``mse``, the default, reads
    ``action`` only).

    Args:
        rule: the gap-acceptance rule the driver yields by (None: the bare IDM + PID driver).
    """

    #: ``action_scale`` of every scripted label.
    SCALE = 0.05

    def __init__(self, rule: GapAcceptance | None):
        self.rule = rule
        self.privileged = ScriptedAction(rule)
        self._label: dict[int, np.ndarray | None] = {}

    @torch.no_grad()
    def label(self, observations: torch.Tensor, segments: Sequence[str | None] | None = None,
              actions: np.ndarray | torch.Tensor | None = None) -> TensorDict:
        """The dataset rows of ``observations`` with the driver's ``actions`` recorded in those states
        (``EpisodeResult.labels``); ``segments`` is ignored."""
        obs = torch.as_tensor(observations, dtype=torch.float32)
        if actions is None or len(actions) != len(obs):
            raise ValueError(f"the scripted labeler labels states online: give the {len(obs)} actions the runner "
                             f"recorded (got {None if actions is None else len(actions)})")
        act = torch.as_tensor(np.asarray(actions), dtype=torch.float32).clamp(-1.0, 1.0)
        loc = torch.atanh(act.clamp(-1.0 + 1e-4, 1.0 - 1e-4))
        return TensorDict(observation=obs, action=act, action_loc=loc, action_scale=torch.full_like(act, self.SCALE),
                          batch_size=[len(obs)])

    def observe_label(self, slot: int, label: np.ndarray | None) -> None:
        """The driver's action in ``slot``'s current state (the runner computes it in the worker)."""
        self._label[slot] = label

    def act(self, obs: np.ndarray, slots: Sequence[int]) -> np.ndarray:
        """Each slot's driver action, as :meth:`observe_label` was told it for this state."""
        missing = [s for s in slots if self._label.get(s) is None]
        if missing:
            raise RuntimeError("ScriptedLabeler drives with the runner's privileged labels: pass "
                               "privileged_label=labeler.privileged to EpisodeRunner.run")
        return np.stack([self._label[s] for s in slots]).astype(np.float32)

    def begin_episode(self, slot: int) -> None:
        """Forgets ``slot``'s last label."""
        self._label.pop(slot, None)

    def end_episode(self, slot: int, result: EpisodeResult) -> None:
        """Nothing to record."""


def shipped_paths(backend: str, kinds: Iterable[str], key: str) -> dict[str, str]:
    """The shipped experts of ``kinds``.

    Args:
        backend: the env backend (``highway``, ``metadrive``…).
        kinds: the scenario kinds.
        key: the config key that asked for them (for error messages).

    Returns:
        ``{kind: experts/<backend>/<kind>/policy.pt}``.

    Raises:
        ConfigError: naming ``key`` when one of them is missing.
    """
    from mope.experts.datasets import shipped_expert

    paths = {k: shipped_expert(backend, k) for k in kinds}
    for k, path in paths.items():
        if not path.is_file():
            raise ConfigError(f"config key `{key}`: the shipped {k} expert {path} is missing; train it "
                              f"(`python train.py stage=expert scenario={k} env={backend}`, then `stage=expert_select`)")
    return {k: str(v) for k, v in paths.items()}


# ------------------------------------------------------------------------------ aggregation
def segment_code(segment: str | None) -> int:
    """An aggregated dataset's ``segment`` column: the index of the row's segment kind in :data:`mope.envs.scenarios.KINDS`
    (-1: none reported)."""
    return KINDS.index(segment) if segment in KINDS else -1


def aggregate(failures: Sequence[EpisodeResult], labeler_runs: Sequence[EpisodeResult],
              labeler: Labeler | RoutedLabeler | ScriptedLabeler, window: int | None = None,
              labeler_min_speed: float | None = None) -> TensorDict:
    """W_k of case generalization: the labelled states of the policy's failure episodes and of the labeler's own episodes on
    the same seeds, with each row's ``seed``, ``source`` (:data:`POLICY_STATE` / :data:`LABELER_STATE`)
    and ``segment`` (:func:`segment_code`: which kind's expert a routed labeler used).

    Args:
        failures: the policy's failure episodes (``record_observations=True``; a routed labeler
            also reads their ``segments``).
        labeler_runs: the labeler's episodes on the failure seeds (``record_observations=True``).
        labeler: labels every state (a :class:`ScriptedLabeler` with the ``labels`` the runner recorded in
            those episodes).
        window: keep only the last ``window`` states of each failure episode (``None``: all).
        labeler_min_speed: leave out the labeler's own states whose speed feature ``obs[SPEED]`` is below this
            (e.g. 0.02: its standstills, where nearly every label is a yield's brake); ``None``: keep all. The
            policy's states are always kept.

    Returns:
        The rows (``observation``, ``action``, ``action_loc``, ``action_scale``, ``seed``, ``source``,
        ``segment``), policy states first; empty when there are no episodes.
    """
    parts = []
    for source, runs in ((POLICY_STATE, failures), (LABELER_STATE, labeler_runs)):
        for r in runs:
            keep = slice(None) if (window is None or source == LABELER_STATE) else slice(-window, None)
            obs, segs = r.observations[keep], (None if r.segments is None else r.segments[keep])
            if isinstance(labeler, ScriptedLabeler):
                if r.labels is None:
                    raise ValueError(f"episode {r.scenario_seed} has no recorded labels for the scripted labeler: run it "
                                     "with privileged_label=labeler.privileged")
                td = labeler.label(torch.as_tensor(np.asarray(obs)), segs, r.labels[keep])
            else:
                td = labeler.label(torch.as_tensor(np.asarray(obs)), segs)
            if source == LABELER_STATE and labeler_min_speed is not None:
                moving = np.asarray(obs)[:, SPEED] >= labeler_min_speed
                td = td[torch.as_tensor(moving)]
                segs = None if segs is None else [x for x, m in zip(segs, moving) if m]
            td.set("seed", torch.full((len(td),), r.scenario_seed, dtype=torch.int64))
            td.set("source", torch.full((len(td),), source, dtype=torch.int64))
            td.set("segment", torch.as_tensor([segment_code(x) for x in segs] if segs is not None else [-1] * len(td),
                                              dtype=torch.int64))
            parts.append(td)
    return torch.cat(parts) if parts else TensorDict({}, batch_size=[0])
