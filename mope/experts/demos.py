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


def scripted_demonstrations(cfg: DictConfig, episodes: int, seed: int, policy_path: str | None = None,
                            successful_only: bool = False, gap_acceptance: bool = False) -> tuple[TensorDict, dict]:
    """Drives ``episodes`` train-split episodes with the scripted driver, or with the deterministic
    (mean) action of the SAC actor in ``policy_path`` (``expert.demonstrations.source=init_policy``:
    a warm-started run's behaviour-cloning term then anchors the actor to where it started;
    ``source=policy``: another trained actor, ``expert.demonstrations.policy``, demonstrates).
    With ``gap_acceptance`` (``source=gap_acceptance``, MetaDrive only) the scripted driver also
    yields to traffic whose route crosses its own (:mod:`mope.envs.yielding`).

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
        raise ConfigError(f"config key `expert.demonstrations.episodes`: the {backend} backend has no scripted "
                          "driver; set it to 0")
    elif gap_acceptance:
        if backend != "metadrive":
            env.close()
            raise ConfigError(f"config key `expert.demonstrations.source`: gap_acceptance is MetaDrive's IDM driver "
                              f"with a yielding rule; the {backend} backend has no such driver. Use source=scripted")
        from mope.envs.yielding import GapAcceptance

        rule = GapAcceptance()

        def drive(_env, _obs):
            return _env.unwrapped.scripted_action(gap_acceptance=rule)
    else:
        def drive(_env, _obs):
            return _env.unwrapped.scripted_action()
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
