"""SAC throughput: gradient updates/s against stable-baselines3, and collection frames/s by workers.

``python benchmarks/sac_speed.py [--threads 1] [--updates 150] [--rounds 3] [--frames 2000] [--fpb 200] [--skip-collect]``

Part 1 times one SAC gradient step (replay sampling included) on 259-dim observations and 2-dim
actions with 256x256 MLPs and batch 256, for mope's ``fused`` and ``sacloss`` update paths and for
SB3's ``SAC.train``, with the same number of torch threads. The paths are timed in alternating
rounds (the CPU is shared, so rounds are interleaved and the median is reported).

Part 2 times the expert's collector on MetaDrive's intersection (the SAC actor choosing actions):
``Collector`` with the env in process vs ``MultiSyncCollector`` with 2 worker processes.
Start-up (MetaDrive boots in 3–15 s) is excluded: the clock starts after the first batch.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

OBS_DIM, ACT_DIM, BATCH, HIDDEN = 259, 2, 256, [256, 256]


def fill_random(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return dict(obs=torch.rand(n, OBS_DIM, generator=g), next_obs=torch.rand(n, OBS_DIM, generator=g),
                action=torch.rand(n, ACT_DIM, generator=g) * 2 - 1, reward=torch.randn(n, 1, generator=g),
                done=torch.rand(n, 1, generator=g) < 0.01)


def make_mope(mode: str, data: dict):
    """A timed callable doing one mope SAC update (sample + step) with ``mode``."""
    from tensordict import TensorDict
    from torchrl.data import Bounded

    from mope.config import compose
    from mope.experts.sac import SACUpdater, make_actor, make_loss, make_optimizer, make_qvalue
    from mope.experts.trainer import make_replay_buffer

    ex = compose([f"expert.update={mode}"]).expert
    spec = Bounded(-1.0, 1.0, shape=(ACT_DIM,))
    actor = make_actor(OBS_DIM, spec, HIDDEN)
    loss, target = make_loss(actor, make_qvalue(OBS_DIM, ACT_DIM, HIDDEN), spec, ex)
    updater = SACUpdater(loss, actor, target, make_optimizer(loss, ex), mode)
    rb = make_replay_buffer(ex)
    n = data["obs"].shape[0]
    rb.extend(TensorDict(observation=data["obs"], action=data["action"],
                         next=TensorDict(observation=data["next_obs"], reward=data["reward"], terminated=data["done"],
                                         done=data["done"], batch_size=[n]), batch_size=[n]))
    return lambda: updater.update(rb.sample())


def make_sb3(data: dict, threads: int):
    """A timed callable doing one SB3 SAC gradient step (``SAC.train(gradient_steps=1)``)."""
    import gymnasium as gym
    from stable_baselines3 import SAC

    class Dummy(gym.Env):
        observation_space = gym.spaces.Box(0.0, 1.0, (OBS_DIM,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)

        def reset(self, *, seed=None, options=None):
            return self.observation_space.sample(), {}

        def step(self, action):
            return self.observation_space.sample(), 0.0, False, False, {}

    n = data["obs"].shape[0]
    model = SAC("MlpPolicy", Dummy(), batch_size=BATCH, buffer_size=n, learning_starts=0, learning_rate=3e-4,
                gamma=0.99, tau=0.005, policy_kwargs={"net_arch": HIDDEN}, device="cpu", verbose=0)
    rb = model.replay_buffer
    rb.observations[:n, 0] = data["obs"].numpy()
    rb.next_observations[:n, 0] = data["next_obs"].numpy()
    rb.actions[:n, 0] = data["action"].numpy()
    rb.rewards[:n, 0] = data["reward"].numpy()[:, 0]
    rb.dones[:n, 0] = data["done"].numpy()[:, 0]
    rb.pos, rb.full = 0, True
    from stable_baselines3.common.logger import configure

    model.set_logger(configure(None, []))
    torch.set_num_threads(threads)  # SB3 sets its own threads on construction; use the same as ours
    return lambda: model.train(gradient_steps=1, batch_size=BATCH)


def bench_updates(threads: int, updates: int, rounds: int) -> dict[str, float]:
    torch.set_num_threads(threads)
    data = fill_random(20_000)
    paths = {"mope fused": make_mope("fused", data), "mope SACLoss": make_mope("sacloss", data),
             "SB3 SAC": make_sb3(data, threads)}
    for step in paths.values():  # warm-up
        for _ in range(10):
            step()
    rates: dict[str, list[float]] = {k: [] for k in paths}
    for _ in range(rounds):
        for name, step in paths.items():
            t = time.perf_counter()
            for _ in range(updates):
                step()
            rates[name].append(updates / (time.perf_counter() - t))
    return {k: statistics.median(v) for k, v in rates.items()}


def bench_collect(workers: int, frames: int, fpb: int) -> float:
    from omegaconf import OmegaConf

    from mope.config import compose
    from mope.experts.sac import make_actor
    from mope.experts.trainer import env_specs, make_collector

    cfg = compose(["env=metadrive", "scenario=intersection", f"expert.num_workers={workers}",
                   f"expert.frames_per_batch={fpb}"])
    OmegaConf.set_struct(cfg, False)
    obs_dim, spec = env_specs(cfg)
    actor = make_actor(obs_dim, spec, HIDDEN)
    collector = make_collector(cfg, actor, total_frames=frames + fpb, random_frames=0, seed=0)
    seen, t = 0, None
    try:
        for batch in collector:
            if t is None:  # the first batch includes start-up
                t = time.perf_counter()
                continue
            seen += batch.numel()
    finally:
        collector.shutdown()
    return seen / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads for every learner")
    ap.add_argument("--updates", type=int, default=150, help="updates per timing round")
    ap.add_argument("--rounds", type=int, default=3, help="alternating timing rounds per path")
    ap.add_argument("--frames", type=int, default=2000, help="timed frames per collector setting")
    ap.add_argument("--fpb", type=int, default=200, help="frames per collector batch (all workers together)")
    ap.add_argument("--skip-collect", action="store_true", help="only time the updates")
    args = ap.parse_args()

    rates = bench_updates(args.threads, args.updates, args.rounds)
    sb3 = rates["SB3 SAC"]
    print(f"\nSAC gradient updates/s (259-d obs, 2-d action, 256x256 MLPs, batch 256, {args.threads} thread(s), "
          f"median of {args.rounds} rounds x {args.updates} updates)")
    print(f"{'learner':<16}{'updates/s':>11}{'vs SB3':>9}")
    for name, r in rates.items():
        print(f"{name:<16}{r:>11.1f}{r / sb3:>8.2f}x")

    if args.skip_collect:
        return
    fps = {w: bench_collect(w, args.frames, args.fpb) for w in (1, 2)}
    print(f"\nCollection frames/s on MetaDrive intersection (SAC actor, {args.frames} timed frames in batches of "
          f"{args.fpb}, start-up excluded)")
    print(f"{'workers':<16}{'frames/s':>11}{'vs 1':>9}")
    for w, r in fps.items():
        print(f"{w:<16}{r:>11.1f}{r / fps[1]:>8.2f}x")


if __name__ == "__main__":
    main()
