"""Continual-learning speed: training samples/s per method, and MoPE's batch-1 action latency.

Every number is measured against the plain MLP in the same run (printed as a ratio).
Goals: a 3-expert MoPE at width 256 acts in ≤ 1 ms; at the authors' column sizes
([259, 1024, 2048, 1024, 1024, 256, 2]) in ≤ 10 ms.

    python benchmarks/continual_speed.py                  # default run, well under 2 minutes
    python benchmarks/continual_speed.py --threads 2 --train-steps 50

One torch thread is the default: on a shared 2-core machine two threads made batch-1 actions
of the large MoPE ~10x slower and the small-network tests ~15x slower (thread contention).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from mope.cl_baselines import fit_task
from mope.methods import make_method, method_classes
from mope.modules import make_policy
from mope.replay import ContinualReplay

OBS, ACT = 259, 2
AUTHORS_HIDDEN = [1024, 2048, 1024, 1024, 256]


def _task(n: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, OBS, generator=g)
    return TensorDict({"observation": obs, "action": torch.tanh(obs[:, :ACT] - 0.5)}, [n])


def training_throughput(name: str, hidden: list[int], steps: int, batch_size: int, n: int, rounds: int = 3) -> float:
    """Samples/s of ``fit_task`` on the second task (so replay, penalties and a second expert
    count): the best of ``rounds`` timed calls, which filters out other load on the machine."""
    torch.manual_seed(0)
    method = make_method(name, seed=0)
    policy = make_policy(method.policy_name, OBS, ACT, hidden_sizes=hidden)
    replay = ContinualReplay(history_size=n // 2, seed=0)
    for task in range(2):
        current = replay.task_buffer(task, _task(n, task))
        policy = method.before_task(task, policy)
        source = method.train_data(task, current, replay.history)
        fit_task(policy, method, source, steps=2, batch_size=batch_size, lr=1e-3)  # warm-up
        if task == 1:
            rates = [
                fit_task(policy, method, source, steps=steps, batch_size=batch_size, lr=1e-3)["samples_per_s"]
                for _ in range(rounds)
            ]
        method.after_task(task, policy, current)
        replay.add_to_history(task)
    return max(rates)


@torch.no_grad()
def action_latency(policy, repeats: int) -> float:
    """Median seconds of one batch-1 action through the test-time call (``Method.act``)."""
    method = make_method("finetune")
    td = TensorDict({"observation": torch.rand(OBS)}, [])
    for _ in range(max(5, repeats // 10)):
        method.act(policy, td)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        method.act(policy, td)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def mope_with(num_experts: int, hidden: list[int]):
    policy = make_policy("mope", OBS, ACT, hidden_sizes=hidden)
    for _ in range(num_experts - 1):
        policy.freeze()
        policy.add_expert()
    return policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--train-steps", type=int, default=20, help="fit_task steps per timed round (best of 3)")
    parser.add_argument("--batch-size", type=int, default=512, help="training batch (the authors used 512)")
    parser.add_argument("--width", type=int, default=256, help="hidden width of the small networks")
    parser.add_argument("--max-experts", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=300, help="timed batch-1 actions per point")
    parser.add_argument("--authors-experts", type=int, default=3, help="experts at the authors' sizes (0: skip)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    hidden = [args.width, args.width]
    print(f"torch {torch.__version__}, {args.threads} thread(s); obs {OBS}, action {ACT}")

    print(f"\n## Training throughput (task 2 of 2, hidden {hidden}, batch {args.batch_size})")
    print(f"{'method':<10}{'policy':<8}{'samples/s':>12}{'vs finetune (MLP)':>20}")
    base = None
    for name, cls in method_classes().items():
        rate = training_throughput(name, hidden, args.train_steps, args.batch_size, n=4096)
        base = base or rate
        print(f"{name:<10}{cls.default_policy:<8}{rate:>12.0f}{rate / base:>19.2f}x")

    print(f"\n## Batch-1 action latency (median of {args.repeats}, Method.act on a TensorDict)")
    mlp = action_latency(make_policy("mlp", OBS, ACT, hidden_sizes=hidden), args.repeats)
    print(f"{'network':<28}{'ms/action':>10}{'vs MLP':>9}")
    print(f"{'MLP ' + str(hidden):<28}{mlp * 1e3:>10.3f}{1.0:>8.2f}x")
    for m in range(1, args.max_experts + 1):
        t = action_latency(mope_with(m, hidden), args.repeats)
        flag = "  (goal ≤ 1 ms)" if m == 3 else ""
        print(f"{f'MoPE {m} expert(s)':<28}{t * 1e3:>10.3f}{t / mlp:>8.2f}x{flag}")
    if args.authors_experts:
        repeats = max(20, args.repeats // 10)
        big = action_latency(make_policy("mlp", OBS, ACT, hidden_sizes=AUTHORS_HIDDEN), repeats)
        print(f"\nauthors' sizes {AUTHORS_HIDDEN} (median of {repeats})")
        print(f"{'MLP':<28}{big * 1e3:>10.3f}{1.0:>8.2f}x")
        for m in range(1, args.authors_experts + 1):
            policy = mope_with(m, AUTHORS_HIDDEN)
            params = sum(p.numel() for p in policy.parameters()) / 1e6
            t = action_latency(policy, repeats)
            flag = "  (goal ≤ 10 ms)" if m == 3 else ""
            print(f"{f'MoPE {m} expert(s), {params:.1f}M':<28}{t * 1e3:>10.3f}{t / big:>8.2f}x{flag}")
            del policy


if __name__ == "__main__":
    main()
