"""Demonstrations from the backend's scripted driver, to seed an expert's replay buffer.

SAC explores the driving scenarios slowly (plain SAC needs >100k frames before its first arrivals
at the left turn); transitions of the scripted lane-following driver (MetaDrive's IDM + PID,
``env.scripted_action()``) show it the route and the arrival reward from the start. They are
ordinary off-policy data: they enter the buffer once, before training, and age out with it.
"""

from __future__ import annotations

import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDict

from mope.config import ConfigError, to_container
from mope.envs.yielding import GapAcceptance


def scripted_demonstrations(cfg: DictConfig, episodes: int, seed: int, policy_path: str | None = None,
                            successful_only: bool = False,
                            gap_acceptance: GapAcceptance | None = None) -> tuple[TensorDict, dict]:
    """Drives ``episodes`` train-split episodes with the scripted driver, or with the deterministic
    (mean) action of the SAC actor in ``policy_path`` (``expert.demonstrations.source=init_policy``:
    a warm-started run's behaviour-cloning term then anchors the actor to where it started;
    ``source=policy``: another trained actor, ``expert.demonstrations.policy``, demonstrates).
    With ``gap_acceptance`` (a :class:`mope.envs.yielding.GapAcceptance`, ``source=gap_acceptance``
    with the rule of ``expert.demonstrations.gap_acceptance``) the scripted driver also yields to
    traffic whose route crosses its own.

    With ``successful_only`` only the episodes that reached their destination are kept (filtered
    demonstrations: a demonstrator that fails in a third of its episodes otherwise fills the
    demonstration share of every batch with its failures).

    The env is closed before returning, so the calling process can build its own MetaDrive engine.

    Returns:
        ``(transitions, stats)``: a TensorDict with the replay-buffer keys (``observation``,
        ``action``, ``next.{observation, reward, terminated, done}``) and
        ``{"episodes", "frames", "success", "kept_episodes"}`` (``success`` is the demonstrator's
        success over all ``episodes`` driven; ``frames`` counts the kept transitions).
    """
    from mope.envs.factory import make_gym_env
    from mope.envs.scenarios import scenario_from_config

    env_cfg = to_container(cfg.env)
    backend = env_cfg.pop("backend")
    env = make_gym_env(scenario_from_config(cfg), backend=backend, split="train", env_cfg=env_cfg)
    if policy_path is not None:
        from mope.experts.checkpoint import load_policy
        from mope.experts.sac import ExpertPolicy

        net = ExpertPolicy(load_policy(policy_path)[0], noise_std=0.0).eval()

        def drive(_env, obs):
            with torch.no_grad():
                return net(torch.as_tensor(np.asarray(obs, dtype=np.float32))[None])[1][0].numpy()
    elif not hasattr(env.unwrapped, "scripted_action"):
        env.close()
        if gap_acceptance is not None:
            raise ConfigError(f"config key `expert.demonstrations.source`: gap_acceptance adds a yielding rule to the "
                              f"backend's scripted driver, and the {backend} backend has none; use init_policy or "
                              "policy, or set expert.demonstrations.episodes=0")
        raise ConfigError(f"config key `expert.demonstrations.episodes`: the {backend} backend has no scripted "
                          "driver; set it to 0")
    else:
        def drive(_env, _obs):
            return _env.unwrapped.scripted_action(gap_acceptance=gap_acceptance)
    obs_l, act_l, next_l, rew_l, term_l, done_l = [], [], [], [], [], []
    successes = kept = 0
    try:
        for ep in range(episodes):
            obs, info = env.reset(seed=seed + ep)
            terminated = truncated = False
            start = len(obs_l)
            while not (terminated or truncated):
                action = np.clip(np.asarray(drive(env, obs), dtype=np.float32), -1.0, 1.0)
                nobs, reward, terminated, truncated, info = env.step(action)
                obs_l.append(obs), act_l.append(action), next_l.append(nobs), rew_l.append(reward)
                term_l.append(terminated), done_l.append(terminated or truncated)
                obs = nobs
            success = bool(info["success"])
            successes += int(success)
            if successful_only and not success:
                for buf in (obs_l, act_l, next_l, rew_l, term_l, done_l):
                    del buf[start:]
            else:
                kept += 1
    finally:
        env.close()
    n = len(obs_l)
    if n == 0:
        raise ConfigError(f"config key `expert.demonstrations.successful_only`: none of the {episodes} demonstration "
                          "episodes reached its destination; drive more episodes or use a better demonstrator")
    td = TensorDict(
        observation=torch.as_tensor(np.stack(obs_l), dtype=torch.float32),
        action=torch.as_tensor(np.stack(act_l), dtype=torch.float32),
        next=TensorDict(
            observation=torch.as_tensor(np.stack(next_l), dtype=torch.float32),
            reward=torch.as_tensor(rew_l, dtype=torch.float32).unsqueeze(-1),
            terminated=torch.as_tensor(term_l).unsqueeze(-1),
            done=torch.as_tensor(done_l).unsqueeze(-1),
            batch_size=[n],
        ),
        batch_size=[n],
    )
    return td, {"episodes": episodes, "frames": n, "success": successes / max(episodes, 1), "kept_episodes": kept}


def score_scripted_driver(cfg: DictConfig, driver: str, episodes: int, offset: int = 0,
                          rule: GapAcceptance | None = None, fresh_env: bool = True) -> dict:
    """The scripted driver's outcomes on held-out episodes: scenario seeds
    ``eval_seeds.start + offset`` onwards, the seeds ``stage=expert_eval`` quotes experts on.

    With ``fresh_env`` (the default since session 41) the simulator is rebuilt for every episode, as the evaluation
    runner does (:class:`mope.eval.EpisodeRunner`), so that an episode's outcome depends only on its seed and the rule:
    MetaDrive carries physics state from one episode into the next. ``fresh_env=False`` reuses one simulator (the CLI's
    ``--reuse-env``), which is how every rate before session 41 was measured.

    ``driver``: ``scripted`` (the backend's scripted driver: MetaDrive's IDM + PID, highway-env's
    pure pursuit) or ``gap_acceptance`` (that driver with ``rule``, by default
    :class:`mope.envs.yielding.GapAcceptance`'s defaults).

    Returns ``{"episodes", "success", "crash", "out_of_road", "timeout", "failed_seeds", "per_episode"}``:
    rates, the scenario seeds of the episodes that did not arrive, and for every episode ``{"seed",
    "outcome"`` (the outcomes that ended it, e.g. ``"crash"`` or ``"crash+out_of_road"``; ``"none"`` when
    none did), ``"steps", "segment"`` (the scenario kind of the block it ended on or towards, the
    labeler's routing key) ``and "route_completion"}``.
    """
    from mope.envs.factory import make_gym_env
    from mope.envs.layout import OUTCOME_KEYS, SEGMENT_KEY
    from mope.envs.scenarios import scenario_from_config

    drivers = ("scripted", "gap_acceptance")
    if driver not in drivers:
        raise ConfigError(f"--driver: got {driver!r}; choose one of {drivers}")
    spec = scenario_from_config(cfg)
    env_cfg = to_container(cfg.env)
    backend = env_cfg.pop("backend")
    rule = (rule or GapAcceptance()) if driver == "gap_acceptance" else None
    env = make_gym_env(spec, backend=backend, split="eval", env_cfg=env_cfg)
    if not hasattr(env.unwrapped, "scripted_action"):
        env.close()
        raise ConfigError(f"config key `env`: the {backend} backend has no scripted driver")
    counts = dict.fromkeys(OUTCOME_KEYS, 0)
    failed, per_episode = [], []
    try:
        for k in range(episodes):
            seed = spec.eval_seeds.start + offset + k
            if fresh_env and k > 0:  # one simulator at a time: close the last episode's first
                env.close()
                env = make_gym_env(spec, backend=backend, split="eval", env_cfg=env_cfg)
            env.reset(seed=seed, options={"scenario_seed": seed})
            steps = 0
            while True:
                _, _, terminated, truncated, info = env.step(env.unwrapped.scripted_action(gap_acceptance=rule))
                steps += 1
                if terminated or truncated:
                    break
            for key in OUTCOME_KEYS:
                counts[key] += int(bool(info[key]))
            if not info["success"]:
                failed.append(seed)
            per_episode.append({"seed": seed, "outcome": "+".join(k for k in OUTCOME_KEYS if info[k]) or "none",
                                "steps": steps, "segment": str(info.get(SEGMENT_KEY)),
                                "route_completion": float(info.get("route_completion", float("nan")))})
    finally:
        env.close()
    return {"episodes": episodes, **{k: v / episodes for k, v in counts.items()}, "failed_seeds": failed,
            "per_episode": per_episode}


def main(argv: list[str] | None = None) -> None:
    """``python -m mope.experts.demos --driver gap_acceptance --episodes 100 env=metadrive scenario=intersection``:
    the scripted driver's success on held-out episodes (config overrides as for train.py)."""
    import argparse

    from mope.config import compose

    parser = argparse.ArgumentParser(prog="python -m mope.experts.demos", description=main.__doc__)
    parser.add_argument("--driver", default="scripted", help="scripted | gap_acceptance")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--offset", type=int, default=0, help="skip the first OFFSET held-out seeds")
    parser.add_argument("--per-episode", action="store_true",
                        help="also print each episode: seed, outcome, steps, the segment it ended on, route completion")
    parser.add_argument("--reuse-env", action="store_true",
                        help="play every episode in one simulator (order-dependent on MetaDrive; the rates before "
                             "session 41 were measured so) instead of a fresh one per episode")
    parser.add_argument("--rule", action="append", default=[], metavar="FIELD=VALUE",
                        help="a GapAcceptance field, e.g. --rule brake=-0.5 (repeatable)")
    parser.add_argument("overrides", nargs="*", help="config overrides, e.g. env=metadrive scenario=intersection")
    args = parser.parse_args(argv)
    if args.episodes <= 0 or args.offset < 0:
        parser.error("--episodes must be > 0 and --offset >= 0")
    from dataclasses import fields

    names = {f.name for f in fields(GapAcceptance)}
    rule = {}
    for item in args.rule:
        name, _, value = item.partition("=")
        if name not in names or not value:
            parser.error(f"--rule {item!r}: give FIELD=VALUE with FIELD one of {sorted(names)}")
        rule[name] = float(value)
    from mope.errors import MopeError

    try:
        cfg = compose(list(args.overrides))
        # The rule of the config (+expert.demonstrations.gap_acceptance.FIELD=VALUE, as an expert run
        # takes it), then --rule on top.
        rule = {**to_container(cfg.expert.demonstrations.get("gap_acceptance") or {}), **rule}
        out = score_scripted_driver(cfg, args.driver, args.episodes, args.offset, GapAcceptance.from_config(rule),
                                    fresh_env=not args.reuse_env)
    except MopeError as err:  # a wrong input: say which, no traceback (as train.py does)
        parser.exit(2, f"mope: {' '.join(str(err).split())}\n")
    print(f"{args.driver}{' ' + str(rule) if rule else ''} on {cfg.scenario} / {cfg.env.backend}, {out['episodes']} held-out episodes from seed "
          f"{cfg.scenarios[cfg.scenario].eval_seeds.start + args.offset}: success {out['success']:.3f}, crash "
          f"{out['crash']:.3f}, out of road {out['out_of_road']:.3f}, timeout {out['timeout']:.3f}; "
          f"failed seeds {out['failed_seeds']}")
    if args.per_episode:
        for ep in out["per_episode"]:
            print(f"  seed {ep['seed']}: {ep['outcome']} after {ep['steps']} steps, on {ep['segment']}, "
                  f"route completion {ep['route_completion']:.2f}")


if __name__ == "__main__":
    main()
