"""Closed-loop evaluation: episodes on held-out seeds, run in worker processes.

The parent process holds the policy. Each worker process holds one simulator (MetaDrive allows one
per process) and plays the episodes it is handed; at every step the parent gathers the
observations of all running episodes, asks the :class:`Actor` for their actions and sends them
back, so the simulators step in parallel. An episode's result depends only on its seed and the
actor, not on ``num_workers`` or the order of the jobs: the simulator is rebuilt for every episode
and the actor is asked one episode at a time (see :class:`EpisodeRunner`). An actor that learns
across episodes (OWL's bandit) still sees them end in an order that depends on ``num_workers``.

No task label reaches the policy: an actor sees observations and an opaque episode slot only.
"""

from __future__ import annotations

import multiprocessing as mp
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Iterable, Protocol, Sequence

import numpy as np

from mope.envs.factory import ensure_standard_start_method
from mope.envs.layout import OUTCOME_KEYS, SEGMENT_KEY
from mope.envs.scenarios import ScenarioSpec


@dataclass
class EpisodeResult:
    """The outcome of one evaluation episode."""

    scenario: str
    scenario_seed: int
    success: bool
    crash: bool
    out_of_road: bool
    timeout: bool
    return_: float
    length: int
    route_completion: float
    observations: np.ndarray | None = None  # (length, obs_dim), when requested
    segments: list[str] | None = None  # the env's ``segment`` at each recorded observation, when requested
    labels: np.ndarray | None = None  # (length, action_dim): the ``privileged_label`` at each step, when requested
    extra: dict = field(default_factory=dict)  # what the actor adds at end_episode (e.g. gate weights)


class Actor(Protocol):
    """What evaluation needs of a policy. Slots identify concurrent episodes, not tasks."""

    def act(self, obs: np.ndarray, slots: Sequence[int]) -> np.ndarray:
        """Actions ``(n, action_dim)`` for observations ``(n, obs_dim)`` of episodes ``slots``."""

    def begin_episode(self, slot: int) -> None:
        """A new episode starts in ``slot``."""

    def end_episode(self, slot: int, result: EpisodeResult) -> None:
        """The episode in ``slot`` ended; the actor may learn from its return and fill ``result.extra``."""

    # Optional: ``observe_segment(slot, segment)``. An actor that defines it is told, before every
    # ``act``, the env's ``segment`` info (mope.envs.layout.SEGMENT_KEY) of the episode in ``slot``,
    # e.g. to route the state to the expert of that part of the route.
    # Optional: ``observe_label(slot, label)``. With ``EpisodeRunner.run(privileged_label=...)`` an
    # actor that defines it is told, before every ``act``, that label of the episode's current state
    # (e.g. :class:`mope.experts.labelers.ScriptedLabeler` drives with it).


class _EnvHolder:
    """Keeps one env (one simulator at a time).

    With ``fresh_env`` (the default) the env is rebuilt for every episode: MetaDrive carries physics
    state from one episode into the next (a seed replayed after another episode drifts by ~1e-5
    within 50 steps, which flips the odd outcome), so an episode's result would depend on which
    episodes its worker played before, i.e. on the number of workers. ``benchmarks/eval_fresh_env.py``
    measures the cost: on MetaDrive's intersection with the shipped expert, 1.06x the time of a
    reused simulator (about 0.6 s per episode, against ~7 s to play one on a loaded 2-core machine).
    Without it the env is rebuilt only when the scenario changes.
    """

    def __init__(self, backend: str, env_cfg: dict, fresh_env: bool = True):
        self.backend, self.env_cfg, self.fresh_env = backend, env_cfg, bool(fresh_env)
        self.key, self.env, self.label_fn = None, None, None

    def reset(self, spec: dict, scenario_seed: int, split: str = "eval", label_fn=None):
        from mope.envs.factory import make_gym_env

        key = repr((split, sorted(spec.items())))
        if key != self.key or self.fresh_env:
            self.close()
            self.env = make_gym_env(spec, backend=self.backend, split=split, env_cfg=self.env_cfg)
            self.key = key
        self.label_fn = label_fn
        obs, info = self.env.reset(options={"scenario_seed": int(scenario_seed)})
        return obs, _segment(info), self._label()

    def _label(self):
        """``label_fn`` of the env's current state (None without one)."""
        return None if self.label_fn is None else np.asarray(self.label_fn(self.env), dtype=np.float32)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        outcome = {k: bool(info[k]) for k in OUTCOME_KEYS}
        outcome["route_completion"] = float(info["route_completion"])
        outcome[SEGMENT_KEY] = _segment(info)
        done = bool(terminated or truncated)
        # The label of the next state; none after the last step (there is no next state to label).
        outcome["label"] = None if done else self._label()
        return obs, float(reward), done, outcome

    def close(self):
        if self.env is not None:
            self.env.close()
            self.env, self.key = None, None


def _segment(info: dict) -> str | None:
    """The info's ``segment`` as a plain string (None where the env reports none, e.g. the toy env)."""
    seg = info.get(SEGMENT_KEY)
    return None if seg is None else str(seg)


def _worker(conn, backend: str, env_cfg: dict, fresh_env: bool = True) -> None:
    import os

    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import torch

    torch.set_num_threads(1)
    holder = _EnvHolder(backend, env_cfg, fresh_env)
    try:
        while True:
            cmd, payload = conn.recv()
            if cmd == "reset":
                conn.send(holder.reset(*payload))
            elif cmd == "step":
                conn.send(holder.step(payload))
            elif cmd == "close":
                break
    except Exception as exc:  # report, don't hang the parent
        conn.send(("error", repr(exc)))
    finally:
        holder.close()
        conn.close()


class _LocalWorker:
    """The in-process stand-in for a worker (``num_workers=0``)."""

    def __init__(self, backend, env_cfg, fresh_env=True):
        self.holder = _EnvHolder(backend, env_cfg, fresh_env)
        self._reply = None

    def send(self, msg):
        cmd, payload = msg
        if cmd == "reset":
            self._reply = self.holder.reset(*payload)
        elif cmd == "step":
            self._reply = self.holder.step(payload)
        elif cmd == "close":
            self.holder.close()

    def recv(self):
        return self._reply


class _RemoteWorker:
    def __init__(self, ctx, backend, env_cfg, fresh_env=True):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker, args=(child, backend, env_cfg, fresh_env), daemon=True)
        self.proc.start()
        child.close()

    def send(self, msg):
        self.conn.send(msg)

    def recv(self):
        reply = self.conn.recv()
        if isinstance(reply, tuple) and len(reply) == 2 and isinstance(reply[0], str) and reply[0] == "error":
            raise RuntimeError(f"evaluation worker failed: {reply[1]}")
        return reply


class EpisodeRunner:
    """A pool of simulator worker processes that plays evaluation episodes for an :class:`Actor`.

    The workers live until :meth:`close` (or the end of a ``with`` block), so consecutive calls of
    :meth:`run` (one per scenario, one per task) pay the process start-up once.

    Args:
        backend: ``metadrive`` or ``highway``.
        env_cfg: backend options.
        num_workers: simulator processes (0: play in this process, one episode at a time).
        fresh_env: rebuild the simulator for every episode (the default), so that an episode's
            result depends only on its seed and the actor, not on the episodes a worker played
            before it; False rebuilds only when the scenario changes (faster, order-dependent).
        batch_actions: ask the actor for all running episodes' actions in one batch. Off by
            default: a batched forward pass rounds differently with the batch size (~1e-5 in the
            return), so results would depend on ``num_workers``; one call per episode does not.

    A privileged label (``run(privileged_label=...)``) is computed in the worker, from the live
    simulator, before every step: e.g. what MetaDrive's scripted driver would do in the state the actor
    is in (:class:`mope.experts.labelers.ScriptedAction`), the online labels of DAgger.
    """

    def __init__(self, backend: str, env_cfg: dict | None = None, num_workers: int = 2, fresh_env: bool = True,
                 batch_actions: bool = False):
        self.fresh_env, self.batch_actions = bool(fresh_env), bool(batch_actions)
        self.backend = backend
        self.env_cfg = {k: v for k, v in dict(env_cfg or {}).items() if k != "backend"}
        self.num_workers = int(num_workers)
        self._workers: list = []

    def _ensure_workers(self, n: int) -> list:
        if self.num_workers <= 0:
            if not self._workers:
                self._workers = [_LocalWorker(self.backend, self.env_cfg, self.fresh_env)]
            return self._workers
        ensure_standard_start_method()
        ctx = mp.get_context("spawn")
        while len(self._workers) < min(self.num_workers, n):
            self._workers.append(_RemoteWorker(ctx, self.backend, self.env_cfg, self.fresh_env))
        return self._workers[: min(self.num_workers, n)]

    def run(
        self,
        actor: Actor,
        jobs: Sequence[tuple[ScenarioSpec, int]],
        record_observations: bool = False,
        max_steps: int | None = None,
        progress: bool = True,
        desc: str = "eval episodes",
        split: str = "eval",
        privileged_label: Any = None,
    ) -> list[EpisodeResult]:
        """Plays one episode per ``(spec, scenario_seed)`` job and returns their results in job order.

        Args:
            actor: the policy under evaluation.
            jobs: episodes to play; seeds must lie in each spec's ``split`` seed range.
            record_observations: keep each episode's observations (for data aggregation).
            max_steps: cap on steps per episode (the scenario horizon applies anyway).
            progress: show a tqdm bar over episodes.
            desc: the bar's label.
            split: the seed range the episodes come from: ``eval`` (held-out, the default) or
                ``train`` (data aggregation probes its failure cases on training seeds).
            privileged_label: a picklable callable ``f(gym_env) -> action`` the worker applies to its
                simulator in every state before the actor acts (None: no labels). Its values are kept as
                each result's ``labels`` (one per step, whatever ``record_observations`` says) and told
                to the actor's ``observe_label(slot, label)`` when it has one. It must not change the
                simulator: the episodes are the same with it and without it.
        """
        from tqdm.auto import tqdm

        if not jobs:
            return []
        order = sorted(range(len(jobs)), key=lambda i: jobs[i][0].name)  # keep a worker on one scenario
        pending = [(i, jobs[i][0].to_dict(), jobs[i][0].name, int(jobs[i][1])) for i in order]
        workers = self._ensure_workers(len(jobs))
        results: list[EpisodeResult | None] = [None] * len(jobs)
        state: dict[int, dict[str, Any]] = {}  # slot -> running episode
        bar = tqdm(total=len(jobs), desc=desc, disable=not progress, leave=False)

        def start(slot: int) -> None:
            if not pending:
                return
            held = getattr(workers[slot], "scenario", None)
            pick = next((k for k, job in enumerate(pending) if job[2] == held), 0)
            index, spec, name, seed = pending.pop(pick)
            workers[slot].send(("reset", (spec, seed, split, privileged_label)))
            workers[slot].scenario = name
            state[slot] = dict(index=index, name=name, seed=seed, obs=None, segment=None, label=None, ret=0.0,
                               steps=0, seen=[], segments=[], labels=[])
            actor.begin_episode(slot)

        try:
            for slot in range(len(workers)):
                start(slot)
            for slot in list(state):
                state[slot]["obs"], state[slot]["segment"], state[slot]["label"] = workers[slot].recv()
            observe_segment = getattr(actor, "observe_segment", None)
            observe_label = getattr(actor, "observe_label", None) if privileged_label is not None else None
            while state:
                slots = sorted(state)
                obs = np.stack([state[s]["obs"] for s in slots]).astype(np.float32)
                if observe_segment is not None:
                    for s in slots:
                        observe_segment(s, state[s]["segment"])
                if observe_label is not None:
                    for s in slots:
                        observe_label(s, state[s]["label"])
                if self.batch_actions:
                    actions = np.asarray(actor.act(obs, slots), dtype=np.float32)
                else:  # one row per call: a batched matmul rounds differently with the batch size
                    actions = np.concatenate([np.asarray(actor.act(obs[k : k + 1], [s]), dtype=np.float32)
                                              for k, s in enumerate(slots)])
                for k, slot in enumerate(slots):
                    if record_observations:
                        state[slot]["seen"].append(state[slot]["obs"])
                        state[slot]["segments"].append(state[slot]["segment"])
                    if privileged_label is not None:
                        state[slot]["labels"].append(state[slot]["label"])
                    workers[slot].send(("step", actions[k]))
                restarted = []
                for slot in slots:
                    ob, reward, done, outcome = workers[slot].recv()
                    ep = state[slot]
                    ep["obs"], ep["ret"], ep["steps"] = ob, ep["ret"] + reward, ep["steps"] + 1
                    ep["segment"], ep["label"] = outcome[SEGMENT_KEY], outcome["label"]
                    if done or (max_steps is not None and ep["steps"] >= max_steps):
                        result = EpisodeResult(
                            scenario=ep["name"], scenario_seed=ep["seed"], return_=ep["ret"], length=ep["steps"],
                            route_completion=outcome["route_completion"],
                            observations=np.stack(ep["seen"]) if record_observations else None,
                            segments=list(ep["segments"]) if record_observations else None,
                            labels=np.stack(ep["labels"]) if privileged_label is not None else None,
                            **{k: outcome[k] for k in OUTCOME_KEYS},
                        )
                        if not done:
                            result.timeout = True
                        actor.end_episode(slot, result)
                        results[ep["index"]] = result
                        del state[slot]
                        bar.update(1)
                        start(slot)
                        if slot in state:
                            restarted.append(slot)
                for slot in restarted:
                    state[slot]["obs"], state[slot]["segment"], state[slot]["label"] = workers[slot].recv()
        except BaseException:
            self.close()  # workers may be mid-episode: never reuse them
            raise
        finally:
            bar.close()
        return results  # type: ignore[return-value]

    def close(self) -> None:
        """Stops the worker processes."""
        for w in self._workers:
            try:
                w.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for w in self._workers:
            if isinstance(w, _RemoteWorker):
                w.proc.join(timeout=10)
                if w.proc.is_alive():
                    w.proc.terminate()
        self._workers = []

    def __enter__(self) -> "EpisodeRunner":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_episodes(
    actor: Actor,
    jobs: Sequence[tuple[ScenarioSpec, int]],
    backend: str,
    env_cfg: dict | None = None,
    num_workers: int = 2,
    **kwargs: Any,
) -> list[EpisodeResult]:
    """One-shot :meth:`EpisodeRunner.run` (starts and stops its own workers)."""
    with EpisodeRunner(backend, env_cfg, num_workers) as runner:
        return runner.run(actor, jobs, **kwargs)


def summarize(results: Iterable[EpisodeResult]) -> dict[str, dict[str, float]]:
    """Per-scenario rates (success, crash, out_of_road, timeout), mean return / length / route completion."""
    by: dict[str, list[EpisodeResult]] = defaultdict(list)
    for r in results:
        by[r.scenario].append(r)
    out = {}
    for name, rs in by.items():
        out[name] = dict(
            episodes=len(rs),
            success=float(np.mean([r.success for r in rs])),
            crash=float(np.mean([r.crash for r in rs])),
            out_of_road=float(np.mean([r.out_of_road for r in rs])),
            timeout=float(np.mean([r.timeout for r in rs])),
            return_=float(np.mean([r.return_ for r in rs])),
            length=float(np.mean([r.length for r in rs])),
            route_completion=float(np.mean([r.route_completion for r in rs])),
        )
    return out


def episode_details(results: Iterable[EpisodeResult]) -> list[dict[str, Any]]:
    """One record per episode (held-out seed, outcome flags, return, length), in play order: what
    ``episodes_task_<t>.json`` and an expert's ``eval.json`` keep so that two policies can be compared
    on the very same episodes (:mod:`mope.report`)."""
    return [dict(seed=r.scenario_seed, success=r.success, crash=r.crash, out_of_road=r.out_of_road,
                 timeout=r.timeout, return_=round(r.return_, 3), length=r.length,
                 **r.extra.get("episode_info", {}))  # the method's own entries (OWL: ``head``)
            for r in results]


def eval_jobs(specs: Sequence[ScenarioSpec], episodes: int, offset: int = 0) -> list[tuple[ScenarioSpec, int]]:
    """The held-out seeds ``offset … offset + episodes - 1`` of every spec (by default the first
    ``episodes``): the same episodes for every method."""
    jobs = []
    for spec in specs:
        if offset + episodes > spec.eval_seeds.num:
            from mope.config import ConfigError

            raise ConfigError(
                f"config key `eval.episodes`: {episodes} episodes from held-out seed {offset} asked but "
                f"scenarios.{spec.name}.eval_seeds holds {spec.eval_seeds.num}; lower eval.episodes (or the offset) "
                f"or raise eval_seeds.num"
            )
        jobs += [(spec, spec.eval_seeds.start + offset + i) for i in range(episodes)]
    return jobs
