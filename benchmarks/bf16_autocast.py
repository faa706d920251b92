"""Behaviour-cloning training steps under bf16 autocast against fp32, by network width, in one run.

This CPU has AMX-BF16: large matmuls run 4–5x faster in bf16 (``../shared`` stack notes), while a
259→256→256→2 MLP is overhead-bound. This prints, for each width, fp32 and bf16 steps/s of one
MSE behaviour-cloning step (forward, backward, Adam) at the given batch, and their ratio, plus
the loss after the same number of steps from the same initial weights (bf16 must still learn).

    python benchmarks/bf16_autocast.py                       # widths 256x256 and the authors' columns
    python benchmarks/bf16_autocast.py --batch 512 --steps 40 --rounds 3

Each figure is the best of ``--rounds`` timed runs (the machine is shared and noisy).
"""

from __future__ import annotations

import argparse
import time

import torch

from mope.modules import make_policy

OBS, ACT = 259, 2
SIZES = {"256x256": [256, 256], "authors": [1024, 2048, 1024, 1024, 256]}


def _data(n: int = 8192, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, OBS, generator=g)
    w = torch.randn(OBS, ACT, generator=g) / OBS**0.5
    return obs, torch.tanh(3 * (obs - 0.5) @ w)


def train(hidden: list[int], bf16: bool, steps: int, batch: int, seed: int = 0) -> tuple[float, float]:
    """Steps/s (timed after 3 warm-up steps) and the final training loss."""
    obs, act = _data()
    torch.manual_seed(seed)
    net = make_policy("mlp", OBS, ACT, hidden_sizes=hidden).module
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(seed)
    loss = torch.tensor(float("nan"))
    t0 = None
    for i in range(steps + 3):
        if i == 3:
            t0 = time.perf_counter()
        idx = torch.randint(len(obs), (batch,), generator=g)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred = net(obs[idx])
        loss = (pred.float() - act[idx]).pow(2).sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return steps / (time.perf_counter() - t0), float(loss.detach())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"BC step, batch {args.batch}, {args.steps} steps, best of {args.rounds}, {args.threads} thread(s)")
    print(f"{'network':>10} {'fp32 steps/s':>13} {'bf16 steps/s':>13} {'bf16/fp32':>10} {'fp32 loss':>10} {'bf16 loss':>10}")
    for name, hidden in SIZES.items():
        fp = [train(hidden, False, args.steps, args.batch) for _ in range(args.rounds)]
        bf = [train(hidden, True, args.steps, args.batch) for _ in range(args.rounds)]
        f, b = max(r for r, _ in fp), max(r for r, _ in bf)
        print(f"{name:>10} {f:13.1f} {b:13.1f} {b / f:10.2f} {fp[0][1]:10.4f} {bf[0][1]:10.4f}")


if __name__ == "__main__":
    main()
