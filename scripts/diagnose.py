"""Diagnoses behind docs/results.md's analysis sections (datasets and run folders under runs/; all
offline except `handover`, which plays the simulator). Each prints one line per measurement.

    # how well BC fits the expert: held-out-episode MSE, one-task vs joint, per budget/width/schedule
    python scripts/diagnose.py imitation metadrive intersection:256x256:5000:constant joint:256x256:20000:cosine
    # can a state tell its task? a 3-way classifier's held-out accuracy, per episode third
    python scripts/diagnose.py recogniser metadrive
    # a MoPE run's gate after every task on held-out dataset states, beside its closed-loop routing
    python scripts/diagnose.py gate runs/continual/scenario_adaptation/metadrive/paper/mope/seed=0 [override ...]
    # does the imitation MSE predict closed-loop success? every one-task run of an imitation-ceiling folder
    python scripts/diagnose.py offline-vs-closed runs/continual/imitation_ceiling/metadrive
    # why EWC forgets: first-order vs actual output change, inactive units, drift share, the first task with the
    # units that switched on held off, dead units (an EWC run folder: the checkpoints before and after task T, default 1)
    python scripts/diagnose.py ewc-anatomy runs/continual/ewc_lambda_validation/highway/paper/ewc_lambda_1000000/seed=0 [T]
    # how well a finished run fits its own data: the last checkpoint's held-out MSE on each task's dataset
    python scripts/diagnose.py heldout runs/continual/imitation_ceiling/metadrive/paper/joint_scaled/seed=* [...]
    # how smooth are the experts' labels? action spread, saturation, step-to-step change within episodes
    python scripts/diagnose.py smoothness metadrive [runs/datasets/metadrive/<scenario>/<key> ...]
    # are early-episode states shared between scenarios? nearest other-scenario state and label gap per step
    python scripts/diagnose.py shared-start metadrive [runs/datasets/metadrive/<scenario>/<key> ...]
    # where does each expert take the car on the shared first straight, and has another task's expert seen such states?
    python scripts/diagnose.py start-lanes metadrive [runs/datasets/metadrive/<scenario>/<key> ...]
    # does a cloned policy fail in the shared first steps? its first K steps driven by an expert instead (simulator)
    python scripts/diagnose.py handover <run folder|experts/<backend>/<s>/policy.pt> <task> <scenario> <K> <expert scenario|clone> <episodes> [--trace] [override ...]
    # gate or expert? a MoPE run's row replayed on its own episodes with one expert acting (or `gate`; simulator)
    python scripts/diagnose.py oracle-route <MoPE run folder> <task> <scenario> <expert index|gate|sticky|E@K> [override ...]
    # where in its episodes a MoPE row's gate hands the scenario to another expert, successes against failures; on a
    # scenario not yet trained after that task (zero-shot), each expert's share of every stretch (simulator)
    python scripts/diagnose.py route-trace <MoPE run folder> <task> <scenario> [override ...]
    # each column offline after a task: its MSE on every task's held-out states, its output's split own / laterals
    python scripts/diagnose.py columns runs/continual/scenario_adaptation/metadrive-paper/paper/mope/seed=3 1
    # a test-time policy option on a finished run: its row's episodes (or the validation block), beside the record
    python scripts/diagnose.py reroute <MoPE run folder> <task> <test|validation> <episodes> policy.route_threshold=0.2
    # how fragile is a driver? a MetaDrive policy.pt on held-out episodes with constant action offsets (steer:accel; simulator)
    python scripts/diagnose.py bias experts/metadrive/intersection/policy.pt intersection 10 0:0 -0.03:0.04 0:0.1
    # who hit whom on highway-env: every crash of an expert (or the scripted driver) on held-out episodes (simulator)
    python scripts/diagnose.py crashes experts/highway/roundabout/policy.pt roundabout 50
    # how far actors are from a driver on its own states (the gap-acceptance demonstrator, or a policy.pt) (simulator)
    python scripts/diagnose.py anchor intersection gap_acceptance 40 experts/metadrive/intersection/policy.pt <snapshot.pt ...>
    # where does a driver fail on urban? per episode: outcome, the blocks it drove (steps on each), where it ended (simulator)
    python scripts/diagnose.py urban routed 20 +scenarios.urban.metadrive.map=XCO [intersection=<policy.pt>] [override ...]
    # where does a MetaDrive roundabout driver fail, by ring size and exit? optionally a speed cap on the smallest rings (simulator)
    python scripts/diagnose.py roundabout experts/metadrive/roundabout/policy.pt experts/metadrive/roundabout/eval.json 20 50
    # dead ReLU units (off on every state of the run's datasets) at init and after each task, per run folder
    python scripts/diagnose.py dead-units runs/continual/scenario_adaptation/metadrive-paper/paper/finetune/seed=1 [...]
    # EWC with a Fisher floor, offline: task 0 -> task 1 from that run's task-0 checkpoint (lambda:floor ...)
    python scripts/diagnose.py ewc-floor runs/continual/ewc_lambda_validation/highway/paper/ewc_lambda_1000/seed=0 1e4:0.01

Datasets are the default-key ones under runs/datasets/<backend>/<scenario>/ (the first folder found;
collect them with `python train.py stage=collect env=<backend> scenario=<s>`). Held-out = the last
10 % of each dataset's episodes (mope.stream_steps.split_episodes).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch
from torch import nn

from mope.config import compose
from mope.envs.layout import LIDAR, OUTCOME_KEYS
from mope.experts.datasets import load_dataset
from mope.modules import unwrap
from mope.results import LATER_KEYS, episode_outcomes, load_checkpoint
from mope.stream_state import make_method, make_policy, restore_policy
from mope.stream_steps import split_episodes

SCENARIOS = ["intersection", "circular", "roundabout"]
torch.set_num_threads(1)


def dataset(backend: str, scenario: str, noise: float = 0.0, run: Path | None = None):
    """The dataset a run trained on (``run``'s results.json names it), else the one the shipped expert
    (``experts/<backend>/<scenario>/policy.pt``) collected with ``noise_std`` ``noise``: a folder of an
    older expert is never picked."""
    root = Path(f"runs/datasets/{backend}/{scenario}")
    if run is not None:
        name = json.loads((Path(run) / "results.json").read_text()).get("identity", {}).get("datasets", {}).get(scenario)
        if name and (root / name).is_dir():
            return load_dataset(root / name)
        sys.exit(f"{run}/results.json names no {scenario} dataset under {root}; collect it first")
    from mope.experts.checkpoint import file_sha256

    sha = file_sha256(Path("experts") / backend / scenario / "policy.pt")
    for folder in sorted(root.glob("*/")):
        meta = json.loads((folder / "meta.json").read_text())
        if float(meta["config"]["dataset"].get("noise_std", 0.0)) == noise and meta.get("expert", {}).get("sha256") == sha:
            return load_dataset(folder)
    sys.exit(f"no {backend} {scenario} dataset of the shipped expert with noise_std {noise} under {root}; collect it first")


def run_config(run_dir: Path, *overrides: str):
    """The config of a run folder: its backend, method, protocol and the policy options its results.json
    records (so a run with, e.g., ``policy.gate_structure=cascade`` is rebuilt as it was), then ``overrides``."""
    res = json.loads((Path(run_dir) / "results.json").read_text())
    # Keys the identity leaves out at their earlier behaviour (a softmax gate recorded no gate_structure).
    recorded = res.get("identity", {}).get("policy", {})
    policy = {**(LATER_KEYS["policy"] if recorded.get("name") == "mope" else {}), **recorded}
    keep = [f"policy.{k}={json.dumps(v)}" for k, v in policy.items() if not k.startswith("_") and k != "name"]
    return compose([f"env={res['backend']}", f"method={res.get('method', 'mope')}",
                    f"protocol={res.get('protocol', 'heldout')}", *keep, *overrides])


def actions(net, obs):
    with torch.no_grad():
        out = net(obs)
    return out[0] if isinstance(out, tuple) else out


def mse(net, td) -> float:
    return float((actions(net, td["observation"]) - td["action"]).pow(2).sum(-1).mean())


# ------------------------------------------------------------------------------------ imitation
def imitation(backend: str, *specs: str) -> None:
    """VARIANT = <scenario|joint>:<hidden, e.g. 256x256>:<steps>:<constant|cosine|step>; batch 512, Adam 1e-3."""
    from mope.cl_baselines.train import forward, lr_at
    from mope.replay.buffers import make_task_buffer

    train, test = {}, {}
    for s in SCENARIOS:
        train[s], test[s] = split_episodes(dataset(backend, s), 0.1)
        print(f"{s}: {len(train[s])} training / {len(test[s])} held-out transitions", flush=True)
    for spec in specs:
        name, hidden, steps, schedule = spec.split(":")
        steps, sizes = int(steps), [int(h) for h in hidden.split("x")]
        cfg = compose([f"env={backend}", "method=finetune", f"policy.hidden_sizes=[{','.join(map(str, sizes))}]"])
        which = SCENARIOS if name == "joint" else [name]
        data = torch.cat([train[s][:] for s in which]) if len(which) > 1 else train[which[0]]
        torch.manual_seed(0)
        policy, method = make_policy(cfg, 259, 2), make_method(cfg)
        source = make_task_buffer(data, seed=0)
        opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
        start = time.perf_counter()
        for t in range(steps):
            for group in opt.param_groups:
                group["lr"] = lr_at(t, steps, 1e-3, schedule)
            batch = source.sample(512)
            loss = method.loss(batch, forward(policy, batch), policy)["loss_bc"]
            opt.zero_grad()
            loss.backward()
            opt.step()
        net = unwrap(policy)
        row = " | ".join(f"{s} train {mse(net, train[s][:8192]):.4f} held-out {mse(net, test[s]):.4f}" for s in which)
        print(f"{spec}: {row} ({time.perf_counter() - start:.0f} s)", flush=True)


# ----------------------------------------------------------------------------------- recogniser
def recogniser(backend: str, hidden: str = "256", steps: str = "4000") -> None:
    torch.manual_seed(0)
    xs, ys, tests = [], [], []
    for k, s in enumerate(SCENARIOS):
        d = dataset(backend, s)
        episode = d["episode"]
        position = torch.zeros(len(d))  # where each step is in its episode, 0..1
        for e in episode.unique():
            idx = (episode == e).nonzero().squeeze(-1)
            position[idx] = torch.linspace(0, 1, len(idx))
        fit, held = split_episodes(d, 0.1)
        xs.append(fit["observation"][:])
        ys.append(torch.full((len(fit),), k))
        tests.append((held["observation"][:], k, position[len(fit):]))
    x, y = torch.cat(xs), torch.cat(ys)
    h = int(hidden)
    net = nn.Sequential(nn.Linear(x.shape[1], h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 3))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    for _ in range(int(steps)):
        i = torch.randint(len(x), (512,))
        loss = nn.functional.cross_entropy(net(x[i]), y[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        for (obs, k, position), s in zip(tests, SCENARIOS):
            pred = net(obs).argmax(-1)
            ok = (pred == k).float()
            thirds = [round(float(ok[(position >= lo) & (position < hi)].mean()), 3)
                      for lo, hi in ((0, 1 / 3), (1 / 3, 2 / 3), (2 / 3, 1.01))]
            shares = [round(float((pred == j).float().mean()), 3) for j in range(3)]
            print(f"{backend} {s}: held-out accuracy {float(ok.mean()):.3f}; by episode third {thirds}; "
                  f"predicted shares {shares}")


# ----------------------------------------------------------------------------------------- gate
def gate(run: str, *overrides: str) -> None:
    """After every task with a gate (task 1 on), per scenario learnt so far: the gate's argmax share of
    each expert and routing accuracy on the held-out 10 % of the run's own dataset of that scenario (the
    expert's states), beside the closed-loop figures results.json recorded for that phase. The rows of
    one scenario across phases show whether later tasks moved its states (drift)."""
    run_dir = Path(run)
    res = json.loads((run_dir / "results.json").read_text())
    backend, tasks = res["backend"], res["tasks"]
    cfg = run_config(run_dir, *overrides)
    held = {s: split_episodes(dataset(backend, s, run=run_dir), 0.1)[1]["observation"][:] for s in tasks}
    for t in range(1, len(tasks)):
        path = run_dir / "checkpoints" / f"task_{t}.pt"
        if not path.is_file():
            break
        net = unwrap(restore_policy(cfg, load_checkpoint(path)["policy"], run_dir))
        for k, s in enumerate(tasks[: t + 1]):
            with torch.no_grad():
                top = net(held[s])[1].argmax(-1)
            share = [round(float((top == j).float().mean()), 3) for j in range(t + 1)]
            phase = [g for g in res.get("gates", {}).get(s, []) if g.get("after_task") == t]
            closed = phase[0].get("argmax_share") if phase else None
            closed_acc = None if closed is None else round(sum(closed[k:]), 3)
            print(f"{run_dir}: after task {t}: {s}: dataset states argmax share {share}, routing accuracy "
                  f"{float((top >= k).float().mean()):.3f}; closed loop argmax share "
                  f"{None if closed is None else [round(c, 3) for c in closed]}, routing accuracy {closed_acc}")


# ---------------------------------------------------------------------------- offline vs closed
def offline_vs_closed(root: str) -> None:
    """Per one-task run (``<root>/only_<s>/<label>/seed=<k>``): the MSE on the clean dataset's last
    10 % of episodes (trained on, unless the run held them out with ``continual.validation.fraction``)
    beside the run's closed-loop success."""
    backend = Path(root).name.split("-")[0]
    cfg = compose([f"env={backend}", "+experiment=imitation_ceiling"])
    held = {}
    for run_dir in sorted(Path(root).glob("only_*/*/seed=*")):
        if not (run_dir / "results.json").is_file():
            continue
        s = run_dir.parent.parent.name.removeprefix("only_")
        if s not in held:
            held[s] = split_episodes(dataset(backend, s), 0.1)[1][:]
        net = unwrap(restore_policy(cfg, load_checkpoint(run_dir / "checkpoints" / "task_0.pt")["policy"], run_dir))
        success = json.loads((run_dir / "results.json").read_text())["matrices"]["success"][-1][0]
        print(f"{s} {run_dir.parent.name} {run_dir.name}: dataset MSE {mse(net, held[s]):.4f}, closed-loop success {success:.2f}")


def heldout(*runs: str) -> None:
    """Per run folder: its last task checkpoint's action MSE on the held-out 10 % of episodes of every
    task's dataset (the very datasets its results.json names; the run trained on them unless it held
    them out with ``continual.validation.fraction``), beside the final closed-loop success."""
    cache: dict[tuple[str, str], object] = {}
    for run in runs:
        run_dir = Path(run)
        res = json.loads((run_dir / "results.json").read_text())
        backend, tasks = res["backend"], res["tasks"]
        last = max(run_dir.glob("checkpoints/task_*.pt"), key=lambda p: int(p.stem.split("_")[1]), default=None)
        if last is None:
            sys.exit(f"{run_dir} has no checkpoints/task_*.pt; run it first")
        net = unwrap(restore_policy(run_config(run_dir), load_checkpoint(last)["policy"], run_dir))
        final = res["matrices"]["success"][int(last.stem.split("_")[1])]
        cells = []
        for k, s in enumerate(tasks):
            key = (s, res["identity"]["datasets"][s])
            if key not in cache:
                cache[key] = split_episodes(dataset(backend, s, run=run_dir), 0.1)[1][:]
            cells.append(f"{s} {mse(net, cache[key]):.4f} (success {final[k]:.2f})")
        print(f"{run_dir} after {last.stem}: held-out MSE " + ", ".join(cells), flush=True)


# ------------------------------------------------------------------------------------------ EWC
def _ewc_policies(run_dir: Path, n: int):
    cfg = run_config(run_dir)
    return cfg, [unwrap(restore_policy(cfg, load_checkpoint(run_dir / "checkpoints" / f"task_{t}.pt")["policy"], run_dir))
                 for t in range(n)]


def ewc_anatomy(run: str, task: str = "1") -> None:
    """Task ``task``'s training dissected from the checkpoints before and after it, on the first task's states.

    For task 1 the checkpoint before is theta*, the anchor of the first task's penalty, so the diagonal-Fisher line
    is that penalty's own measure. For a later task it is the Fisher of the first task's states at the checkpoint
    before (EWC's penalty for the first task is anchored at theta* with theta*'s Fisher), so read it as a local one.
    """
    from torch.func import functional_call, jvp

    from mope.cl_baselines.ewc import diagonal_fisher

    run_dir = Path(run)
    res = json.loads((run_dir / "results.json").read_text())
    backend, tasks = res["backend"], res["tasks"]
    t = int(task)
    if not 1 <= t < len(tasks):
        sys.exit(f"ewc-anatomy: task {task} is not one of this run's later tasks 1..{len(tasks) - 1}")
    cfg, nets = _ewc_policies(run_dir, t + 1)
    net0, net1 = nets[t - 1], nets[t]
    before, after = ("at theta*" if t == 1 else f"after task {t - 1}"), f"after task {t}"
    old = tasks[0]
    g = torch.Generator().manual_seed(0)
    d = dataset(backend, old, run=run_dir)
    obs = d[torch.randperm(len(d), generator=g)[:1024]]["observation"]
    p0 = {k: v.detach() for k, v in net0.named_parameters()}
    p1 = {k: v.detach() for k, v in net1.named_parameters()}
    fisher = diagonal_fisher(net0, obs, dict(net0.named_parameters()))
    f = lambda p: (lambda o: o[0] if isinstance(o, tuple) else o)(functional_call(net0, p, (obs,)))  # noqa: E731
    for frac in (1.0, 0.1, 0.01):
        delta = {k: frac * (p1[k] - p0[k]) for k in p0}
        out0, lin = jvp(f, (p0,), (delta,))
        with torch.no_grad():
            actual = (f({k: p0[k] + delta[k] for k in p0}) - out0).pow(2).sum(-1).mean()
        diag = sum((fisher[k] * delta[k].pow(2)).sum() for k in fisher)
        print(f"step fraction {frac}: actual E|dmu|^2 {float(actual):.4g}, first order (full Gauss-Newton) "
              f"{float(lin.pow(2).sum(-1).mean()):.4g}, diagonal Fisher {float(diag):.4g}")
    # what the actions became: imitation MSE, mean action and saturated share on both tasks' states
    for name in tasks[: t + 1]:
        data = d if name == old else dataset(backend, name, run=run_dir)
        td = data[torch.randperm(len(data), generator=g)[:1024]]
        for tag, net in ((before, net0), (after, net1)):
            a = actions(net, td["observation"])
            print(f"{name} states, {tag}: MSE {mse(net, td):.4f}, mean action "
                  f"{[round(float(v), 3) for v in a.mean(0)]}, std {[round(float(v), 3) for v in a.std(0)]}, "
                  f"|a|>0.99 share {float((a.abs() > 0.99).float().mean()):.3f}")
    # ReLU units inactive on every task-0 state, and where the drift went
    linears = [m for m in net0.modules() if isinstance(m, nn.Linear)]
    linears1 = [m for m in net1.modules() if isinstance(m, nn.Linear)]
    h0, h1 = obs, obs
    with torch.no_grad():
        for i, (a, b) in enumerate(zip(linears[:-1], linears1[:-1])):
            h0, h1 = torch.relu(a(h0)), torch.relu(b(h1))
            off = (h0 > 0).float().mean(0) == 0
            on_now = (h1 > 0).float().mean(0) > 0
            drift = (b.weight - a.weight).pow(2).sum(1) + (b.bias - a.bias).pow(2)
            print(f"hidden layer {i + 1}: {int(off.sum())}/{len(off)} units off on every {old} state {before}; "
                  f"{int((off & on_now).sum())} of them on {after}; their incoming weights hold "
                  f"{float(drift[off].sum() / drift.sum()):.2f} of the layer's squared drift")
        # how much of the forgetting those units carry: the task-1 network with them held off, then with every
        # hidden unit held off wherever it was off at theta* (state by state)
        td = d[torch.randperm(len(d), generator=g)[:1024]]
        x = td["observation"]
        pattern0, h = [], x
        for a in linears[:-1]:
            h = torch.relu(a(h))
            pattern0.append(h > 0)

        def task1_out(hold):
            h = x
            for k, b in enumerate(linears1[:-1]):
                h = hold(k, torch.relu(b(h)))
            return linears1[-1](h)

        squash = getattr(net1, "_squash", None)  # MLPPolicyNet's own (mope.modules.squash)
        if squash is None or not torch.allclose(squash(task1_out(lambda k, h: h)), actions(net1, x), atol=1e-5):
            sys.exit("ewc-anatomy: the policy is not an MLPPolicyNet of Linear/ReLU layers; cannot mask units")

        def task1_mse(hold) -> float:
            return float((squash(task1_out(hold)) - td["action"]).pow(2).sum(-1).mean())

        def newly_on(k, h):
            switched = ~pattern0[k].any(0) & (h > 0).any(0)
            return h * (~switched).float()

        print(f"{old} MSE {after}: {task1_mse(lambda k, h: h):.4f}; with the units off {before} that "
              f"switched on held off: {task1_mse(newly_on):.4f}; with every unit held off where it was off {before}: "
              f"{task1_mse(lambda k, h: h * pattern0[k].float()):.4f} ({before}: {mse(net0, td):.4f})")
    # dead units: off on every state of every task's dataset, so no task can give them a gradient
    every, action_dim = _states_of_every_task(run_dir, g)
    init = unwrap(make_policy(cfg, every.shape[-1], action_dim))
    for tag, net in (("initial weights", init), (before, net0), (after, net1)):
        print(f"{tag}: units off on all {len(every)} states of the run's datasets: {_dead_text(net, every)}")


def _states_of_every_task(run_dir: Path, g: torch.Generator, n: int = 4096) -> tuple[torch.Tensor, int]:
    """``n`` random states of each dataset the run trained on, stacked, and the datasets' action size."""
    res = json.loads((run_dir / "results.json").read_text())
    parts = []
    for scenario in res["tasks"]:
        data = dataset(res["backend"], scenario, run=run_dir)
        parts.append(data[torch.randperm(len(data), generator=g)[:n]]["observation"])
    return torch.cat(parts), data["action"].shape[-1]


def _dead_text(net: nn.Module, obs: torch.Tensor) -> str:
    """Per ReLU output in ``net(obs)``: units whose output is 0 on every state, of the width. Every ReLU here goes
    through ``torch.relu`` (``nn.ReLU`` calls it, progressive columns call it directly), so that call is recorded;
    an output is named by the ``nn.ReLU`` module it ran in, else by its place among the direct calls."""
    outputs: list[tuple[str, torch.Tensor]] = []
    inside: list[str] = []

    def leave(mod, args, out) -> None:  # a forward hook that returned a value would replace the output
        inside.pop()

    hooks = []
    for name, m in net.named_modules():
        if isinstance(m, nn.ReLU):
            hooks.append(m.register_forward_pre_hook(lambda mod, args, name=name: inside.append(name)))
            hooks.append(m.register_forward_hook(leave))
    relu = torch.relu
    direct = [0]

    def recorded_relu(x):
        out = relu(x)
        if not inside:
            direct[0] += 1
        outputs.append((inside[-1] if inside else f"relu {direct[0]}", out))
        return out

    torch.relu = recorded_relu
    try:
        actions(net, obs)
    finally:
        torch.relu = relu
        for h in hooks:
            h.remove()
    return ", ".join(f"{name} {int((out <= 0).reshape(-1, out.shape[-1]).all(0).sum())}/{out.shape[-1]}"
                     for name, out in outputs) or "no ReLU"


def dead_units(*runs: str) -> None:
    """Dead ReLU units of each run's policy (initial weights, then every task's checkpoint): off on every one of
    4096 states of each dataset the run trained on, so no task of the stream can give them a gradient."""
    g = torch.Generator().manual_seed(0)
    for run in runs:
        run_dir = Path(run)
        cfg = run_config(run_dir)
        obs, action_dim = _states_of_every_task(run_dir, g)
        checkpoints = sorted((run_dir / "checkpoints").glob("task_*.pt"), key=lambda f: int(f.stem.split("_")[1]))
        nets = [("initial weights", unwrap(make_policy(cfg, obs.shape[-1], action_dim)))]
        nets += [(f.stem, unwrap(restore_policy(cfg, load_checkpoint(f)["policy"], run_dir))) for f in checkpoints]
        for tag, net in nets:
            print(f"{run} {tag}: dead units on {len(obs)} states: {_dead_text(net, obs)}", flush=True)


def ewc_floor(run: str, *specs: str) -> None:
    from mope.cl_baselines.ewc import EWC
    from mope.cl_baselines.train import fit_task
    from mope.replay.buffers import make_task_buffer

    run_dir = Path(run)
    backend = json.loads((run_dir / "results.json").read_text())["backend"]
    cfg = compose([f"env={backend}", "method=ewc"])
    saved = load_checkpoint(run_dir / "checkpoints" / "task_0.pt")["policy"]
    data = {s: dataset(backend, s) for s in SCENARIOS[:2]}
    g = torch.Generator().manual_seed(1)
    test = {s: d[torch.randperm(len(d), generator=g)[:4096]] for s, d in data.items()}
    old, new = SCENARIOS[:2]
    for spec in specs:
        lam, floor = (float(v) for v in spec.split(":"))
        torch.manual_seed(0)
        policy = restore_policy(cfg, saved, run_dir)
        method = EWC(ewc_lambda=lam, fisher_floor=floor, seed=0, name="ewc")
        method.after_task(0, policy, make_task_buffer(data[old], seed=0))
        before = mse(unwrap(policy), test[old])
        stats = fit_task(policy, method, make_task_buffer(data[new], seed=1), 5000, 512, 1e-3)
        net = unwrap(policy)
        print(f"lambda={lam:g} floor={floor:g}: {old} MSE {before:.4f} -> {mse(net, test[old]):.4f}, "
              f"{new} MSE {mse(net, test[new]):.4f}, loss_ewc {stats.get('loss_ewc', 0):.4f}", flush=True)


# ----------------------------------------------------------------------------------- smoothness
def smoothness(backend: str, *folders: str) -> None:
    """Per dataset: the label actions' std per dimension, the share with |a| > 0.99, and the squared
    change of the action between consecutive steps of one episode (mean and median). A label that
    jumps from step to step is a harder function of the state for the same network and budget."""
    paths = [Path(f) for f in folders] or sorted(Path(f"runs/datasets/{backend}").glob("*/*/"))
    for folder in paths:
        td = load_dataset(folder)
        a, ep = td["action"].float(), td["episode"]
        same = ep[1:] == ep[:-1]
        change = (a[1:] - a[:-1]).pow(2).sum(-1)[same]
        meta = json.loads((folder / "meta.json").read_text())
        expert = str(meta.get("expert_sha256") or meta.get("expert", {}).get("sha256", ""))[:8]
        print(f"{folder.parent.name:>12} {folder.name} expert {expert or '?':8}: rows {len(a)}, "
              f"std steer/throttle {a[:, 0].std():.3f}/{a[:, 1].std():.3f}, "
              f"|a|>0.99 {(a.abs() > 0.99).float().mean():.3f}, "
              f"step change mean {change.mean():.4f} median {change.median():.5f}", flush=True)


# --------------------------------------------------------------------------------- shared start
def _step_in_episode(episode: torch.Tensor) -> torch.Tensor:
    """Each row's step index within its episode (rows of an episode are contiguous)."""
    idx = torch.zeros(len(episode), dtype=torch.long)
    bounds = [0, *(torch.nonzero(torch.diff(episode)).squeeze(-1) + 1).tolist(), len(episode)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        idx[a:b] = torch.arange(b - a)
    return idx


def shared_start(backend: str, *folders: str) -> None:
    """Per scenario and step k of an episode (150 episodes): the median distance from its state to the
    nearest state of the *other* scenarios' datasets and the gap between the two labels (L2 over the
    action), beside the same for the nearest state of another episode of its own dataset. A distance
    near 0 with a label gap > 0 is a state no task-agnostic policy can get right for every scenario."""
    paths = [Path(f) for f in folders] or [next(iter(sorted(Path(f"runs/datasets/{backend}/{s}").glob("*/"))))
                                           for s in SCENARIOS]
    data = {p.parent.name: load_dataset(p)[:50000] for p in paths}
    steps = {s: _step_in_episode(d["episode"]) for s, d in data.items()}
    for s, d in data.items():
        others = torch.cat([o["observation"] for k, o in data.items() if k != s])
        other_y = torch.cat([o["action"] for k, o in data.items() if k != s])
        row = []
        for k in (0, 1, 2, 3, 5, 8, 12, 20, 40):
            sel = (steps[s] == k).nonzero().squeeze(-1)[:150]
            if not len(sel):
                continue
            obs, y = d["observation"][sel], d["action"][sel]
            dist, j = torch.cdist(obs, others).min(1)
            gap = (y - other_y[j]).norm(dim=-1)
            own = torch.cdist(obs, d["observation"])
            own[d["episode"][sel][:, None] == d["episode"][None, :]] = float("inf")
            own_dist, jo = own.min(1)
            own_gap = (y - d["action"][jo]).norm(dim=-1)
            row.append(f"k{k}: other {dist.median():.3f}/{gap.median():.2f} own {own_dist.median():.3f}/{own_gap.median():.2f}")
        print(f"{s} ({paths[list(data).index(s)].name}): " + " | ".join(row), flush=True)


#: State dim 0 (distance to the left road edge) is divided by the total road width: 18 m on the first straight
#: of every MetaDrive scenario here, so ``x * ROAD_WIDTH_M`` is that distance in metres.
ROAD_WIDTH_M = 18


def start_lanes(backend: str, *folders: str) -> None:
    """Where each expert takes the car on the first straight. Per scenario: how many distinct step-0 states
    its episodes start from in the ego-and-navigation dims (0-18; the lidar after them sees the traffic) and
    whether they equal the other scenarios'; then per step k the mean steer and acceleration label and the
    distance to the left road edge (state dim 0, x 18 m), mean and standard deviation over the episodes. Two
    experts whose distances part by many standard deviations leave the car where the other never drove."""
    paths = [Path(f) for f in folders] or [next(iter(sorted(Path(f"runs/datasets/{backend}/{s}").glob("*/"))))
                                           for s in SCENARIOS]
    data = {p.parent.name: load_dataset(p) for p in paths}
    steps = {s: _step_in_episode(d["episode"]) for s, d in data.items()}
    starts = {s: torch.unique(d["observation"][steps[s] == 0, :LIDAR.start], dim=0) for s, d in data.items()}
    for s, rows in starts.items():
        same = [o for o, other in starts.items() if o != s and any(torch.equal(r, q) for r in rows for q in other)]
        print(f"{s}: {len(rows)} distinct step-0 ego+navigation state(s) over {int((steps[s] == 0).sum())} episodes; "
              f"shared with: {', '.join(same) or 'none'}", flush=True)
    for s, d in data.items():
        row = []
        for k in (0, 5, 10, 15, 20, 25, 30, 40):
            sel = steps[s] == k
            if sel.sum() < 2:
                continue
            a, x = d["action"][sel].float(), d["observation"][sel, 0].float() * ROAD_WIDTH_M
            row.append(f"k{k}: steer {a[:, 0].mean():+.2f} acc {a[:, 1].mean():+.2f} left {x.mean():.2f} ± {x.std():.2f} m")
        print(f"{s}: " + " | ".join(row), flush=True)


def handover(run: str, task: str, scenario: str, steps: str, expert: str, episodes: str, *overrides: str) -> None:
    """A continual run's policy after ``task`` plays ``episodes`` eval episodes of ``scenario`` (the
    seeds of the run's final evaluation: offset ``eval_offset``), its first ``steps`` steps driven by
    the shipped ``expert`` of that name (``clone``: none); the run's backend, method, protocol and policy
    options are read from its results.json (``run_config``). ``run`` may instead be a shipped expert's
    ``experts/<backend>/<scenario>/policy.pt`` (``task`` is then ignored and the protocol is an override,
    e.g. ``protocol=paper``): can that expert itself take the car over from another one? An override
    ``continual.eval.offset=K`` plays seeds ``start + K`` on instead of the run's own, so two runs whose final
    evaluations used different blocks can be compared on the same episodes. ``--trace`` also prints, per
    episode, every 4th step from 20 to 80: the distance to the left road edge (state dim 0 × 18 m; MetaDrive),
    the action taken and the action the shipped expert of ``scenario`` would take there. Prints the success count."""
    import numpy as np

    from mope.envs.factory import make_gym_env
    from mope.envs.scenarios import scenario_from_config
    from mope.experts.labelers import Labeler

    trace = "--trace" in overrides
    overrides = tuple(o for o in overrides if o != "--trace")
    run_dir = Path(run)
    if run_dir.suffix == ".pt":
        backend = run_dir.parent.parent.name
        cfg = compose([f"env={backend}", *overrides])
        driver = Labeler(run_dir)
        drive = lambda o: driver.act(o, [0])[0]  # noqa: E731
    else:
        res = json.loads((run_dir / "results.json").read_text())
        backend = res["backend"]
        # the run's own method, policy (a MoPE run's gate and columns) and seed block, unless an override names another
        cfg = run_config(run_dir, f"continual.eval.offset={int(res.get('eval_offset') or 0)}", *overrides)
        net = unwrap(restore_policy(cfg, load_checkpoint(run_dir / "checkpoints" / f"task_{int(task)}.pt")["policy"], run_dir))
        net.eval()
        drive = lambda o: actions(net, torch.as_tensor(o))[0].numpy()  # noqa: E731
    offset = int(cfg.continual.eval.get("offset", 0))
    prefix = None if expert == "clone" else Labeler(f"experts/{backend}/{expert}/policy.pt")
    spec = scenario_from_config(cfg, scenario)
    env_cfg = {k: v for k, v in cfg.env.items() if k != "backend"}
    own = Labeler(f"experts/{backend}/{scenario}/policy.pt") if trace else None
    wins, start = 0, spec.eval_seeds.start + offset
    for i in range(int(episodes)):
        env = make_gym_env(spec, backend=backend, split="eval", env_cfg=env_cfg)
        obs, info = env.reset(options={"scenario_seed": start + i})
        line = []
        for k in range(spec.horizon):
            o = np.asarray(obs, dtype=np.float32)[None]
            a = prefix.act(o, [0])[0] if prefix is not None and k < int(steps) else drive(o)
            if own is not None and 20 <= k <= 80 and k % 4 == 0:
                e = own.act(o, [0])[0]
                line.append(f"{k}: {o[0, 0] * ROAD_WIDTH_M:.2f} m a ({a[0]:+.2f}, {a[1]:+.2f}) {scenario} expert ({e[0]:+.2f}, {e[1]:+.2f})")
            obs, _, terminated, truncated, info = env.step(a)
            if terminated or truncated:
                break
        wins += bool(info["success"])  # the wrappers' outcome (mope.envs.layout.OUTCOME_KEYS), not MetaDrive's arrive_dest
        if own is not None:
            outcome = next((key for key in OUTCOME_KEYS if info.get(key)), "timeout")
            print(f"seed {start + i}: {outcome} at step {k + 1} | " + " | ".join(line), flush=True)
        env.close()
    print(f"{run_dir} task {task}, {scenario} (seeds {start}-{start + int(episodes) - 1}): first {steps} steps by "
          f"{expert}: success {wins}/{episodes}", flush=True)


def oracle_route(run: str, task: str, scenario: str, expert: str, *overrides: str) -> None:
    """A MoPE run's policy after ``task`` plays ``scenario`` on the very episodes that row evaluated
    (its ``episodes_task_<task>.json``) with one expert acting on every step (``gate``: the run's own
    routing), so a drop can be laid on the gate (misrouting) or on the expert itself. Prints the
    success count beside the row's recorded one on the same episodes."""
    import numpy as np

    from mope.envs.scenarios import scenario_from_config
    from mope.eval import EpisodeRunner

    run_dir = Path(run)
    res = json.loads((run_dir / "results.json").read_text())
    cfg = run_config(run_dir, *overrides)
    net = unwrap(restore_policy(cfg, load_checkpoint(run_dir / "checkpoints" / f"task_{int(task)}.pt")["policy"], run_dir))
    net.eval()
    recorded = episode_outcomes(json.loads((run_dir / f"episodes_task_{int(task)}.json").read_text())[scenario])

    first, _, first_steps = expert.partition("@")  # "E@K": expert E acts on the first K steps, then the gate
    if first_steps and not (first.isdigit() and first_steps.isdigit()):
        sys.exit(f"oracle-route: {expert!r}: the handover form is <expert index>@<steps>, e.g. 0@25")

    class OneExpert:
        """``gate``: the run's routing; ``sticky``: the expert with the largest gate weight averaged
        over the episode so far (soft weights); an index: that expert alone; ``E@K``: expert E on the
        first K steps of each episode, the gate after."""

        def __init__(self) -> None:
            self.running: dict[int, np.ndarray] = {}
            self.steps: dict[int, int] = {}

        def act(self, obs: np.ndarray, slots) -> np.ndarray:
            with torch.no_grad():
                if first_steps:
                    action, _, expert_actions, _ = net(torch.as_tensor(obs))
                    out = []
                    for k, slot in enumerate(slots):
                        out.append((expert_actions[k, int(first)] if self.steps[slot] < int(first_steps) else action[k]).numpy())
                        self.steps[slot] += 1
                    return np.stack(out)
                if expert != "sticky":
                    action, _, expert_actions, _ = net(torch.as_tensor(obs))
                    return (action if expert == "gate" else expert_actions[:, int(expert)]).numpy()
                routing, net.routing = net.routing, "soft"
                _, weights, expert_actions, _ = net(torch.as_tensor(obs))
                net.routing = routing
            out = []
            for k, slot in enumerate(slots):
                total = self.running[slot] = self.running.get(slot, 0) + weights[k].numpy()
                out.append(expert_actions[k, int(total.argmax())].numpy())
            return np.stack(out)

        def begin_episode(self, slot: int) -> None:
            self.running.pop(slot, None)
            self.steps[slot] = 0

        def end_episode(self, slot: int, result) -> None:
            pass

    spec = scenario_from_config(cfg, scenario)
    env_cfg = {k: v for k, v in cfg.env.items() if k != "backend"}
    with EpisodeRunner(res["backend"], env_cfg, 0) as runner:
        results = runner.run(OneExpert(), [(spec, seed) for seed in recorded], progress=False)
    wins = sum(r.success for r in results)
    acting = expert if expert in ("gate", "sticky") else (f"expert {first} for {first_steps} steps, then the gate"
                                                            if first_steps else f"expert {expert}")
    print(f"{run_dir} task {task}, {scenario}: acting {acting}: success "
          f"{wins}/{len(results)}; the row recorded {sum(recorded.values())}/{len(recorded)} on the same episodes", flush=True)


def route_trace(run: str, task: str, scenario: str, *overrides: str) -> None:
    """Which expert acted at each step of a MoPE row's own episodes (the gate acting, as in the run), by outcome:
    the share of steps on the scenario's own expert in each stretch of the episode, the first step handed to
    another expert, and how the failures ended. Replays ``episodes_task_<task>.json``'s episodes of ``scenario``.
    With ``policy.routing=top1`` (the default) the expert counted is the one that acted; with soft routing, the one
    with the largest weight. On a scenario the run has not trained by ``task`` (zero-shot transfer) there is no own
    expert: each stretch prints every expert's share of the acting steps."""
    import numpy as np

    from mope.envs.scenarios import scenario_from_config
    from mope.eval import EpisodeRunner

    run_dir = Path(run)
    res = json.loads((run_dir / "results.json").read_text())
    if scenario not in res["tasks"]:
        sys.exit(f"route-trace: {scenario} is not one of the run's tasks {res['tasks']} ({run_dir}/results.json)")
    # a scenario not yet trained after ``task`` (zero-shot) has no own expert: each stretch then prints every
    # expert's share of the acting steps instead of the own expert's
    own = res["tasks"].index(scenario)
    own = own if own <= int(task) else None
    cfg = run_config(run_dir, *overrides)
    net = unwrap(restore_policy(cfg, load_checkpoint(run_dir / "checkpoints" / f"task_{int(task)}.pt")["policy"], run_dir))
    net.eval()
    recorded = episode_outcomes(json.loads((run_dir / f"episodes_task_{int(task)}.json").read_text())[scenario])

    class Tracing:
        def __init__(self) -> None:
            self.acting: dict[int, list[int]] = {}

        def act(self, obs: np.ndarray, slots) -> np.ndarray:
            with torch.no_grad():
                action, weights, _, _ = net(torch.as_tensor(obs))
            for k, slot in enumerate(slots):
                self.acting[slot].append(int(weights[k].argmax()))
            return action.numpy()

        def begin_episode(self, slot: int) -> None:
            self.acting[slot] = []

        def end_episode(self, slot: int, result) -> None:
            result.extra["acting"] = self.acting.pop(slot)

    spec = scenario_from_config(cfg, scenario)
    env_cfg = {k: v for k, v in cfg.env.items() if k != "backend"}
    with EpisodeRunner(res["backend"], env_cfg, 0) as runner:
        results = runner.run(Tracing(), [(spec, seed) for seed in recorded], progress=False)
    stretches = ((0, 25), (25, 50), (50, 100), (100, 200), (200, 10**9))
    print(f"{run_dir} task {task}, {scenario}: {sum(r.success for r in results)}/{len(results)} successes "
          f"(recorded {sum(recorded.values())}/{len(recorded)}); own expert {own if own is not None else 'none (not yet trained)'}",
          flush=True)
    n_experts = int(task) + 1
    for tag, group in (("successes", [r for r in results if r.success]), ("failures", [r for r in results if not r.success])):
        if not group:
            continue
        acting = [np.asarray(r.extra["acting"]) for r in group]
        shares = []
        for lo, hi in stretches:
            part = [a[lo:hi] for a in acting if len(a) > lo]
            if part:
                steps = np.concatenate(part)
                share = (f"{float(np.mean(steps == own)):.2f}" if own is not None else
                         str([round(float(x), 2) for x in np.bincount(steps, minlength=n_experts) / len(steps)]))
                shares.append(f"steps {lo}-{hi if hi < 10**9 else 'end'}: {share} (of {len(part)})")
        experts = np.bincount(np.concatenate(acting), minlength=n_experts) / sum(len(a) for a in acting)
        ends = {k: sum(getattr(r, k) for r in group) for k in ("crash", "out_of_road", "timeout")}
        line = (f"  {tag} ({len(group)}): length {np.mean([r.length for r in group]):.0f} steps; share acting by expert "
                f"{[round(float(x), 3) for x in experts]}; ")
        if own is None:
            line += f"by stretch: {'; '.join(shares)}"
        else:
            first = [int(np.flatnonzero(a != own)[0]) for a in acting if (a != own).any()]
            line += (f"own-expert share by stretch: {'; '.join(shares)}; {len(first)} handed a step to another expert, "
                     f"first at step {'/'.join(str(int(q)) for q in np.percentile(first, [10, 50, 90])) if first else '-'}"
                     " (10/50/90 %)")
        print(line + (f"; ended: {ends}" if tag == "failures" else ""), flush=True)


def columns(run: str, task: str, *overrides: str) -> None:
    """Each column of a MoPE or PEN run after ``task``, offline, on the held-out 10 % of every task's dataset (trained
    yet or not): the column's action MSE against that dataset's expert labels, and how its output layer splits its
    linear output between its own last hidden layer (``V_i h_i``) and the laterals from the earlier columns
    (``Σ U_ij h_j``): the laterals' share of the two parts' norms, averaged over states. With the weights' norms,
    this tells whether a column drives an untrained scenario on its own features or on an older column's."""
    run_dir = Path(run)
    res = json.loads((run_dir / "results.json").read_text())
    cfg = run_config(run_dir, *overrides)
    net = unwrap(restore_policy(cfg, load_checkpoint(run_dir / "checkpoints" / f"task_{int(task)}.pt")["policy"], run_dir))
    net.eval()
    from mope.modules.progressive import ProgressiveColumns

    stack = getattr(net, "columns", None)
    if not isinstance(stack, ProgressiveColumns):
        sys.exit(f"columns: {run_dir} is not a MoPE or PEN run (its policy has no progressive columns)")
    width = stack.sizes[-2]
    for i, col in enumerate(stack.columns):
        w = col[-1].weight
        print(f"{run_dir} after task {task}: column {i}: output layer |own| {float(w[:, i * width:].norm()):.3f}, "
              f"|laterals| {float(w[:, : i * width].norm()):.3f}, |bias| {float(col[-1].bias.norm()):.3f}", flush=True)
    for scenario in res["tasks"]:
        held = split_episodes(dataset(res["backend"], scenario, run=run_dir), 0.1)[1]
        with torch.no_grad():  # one pass: each column's squashed output is its action (PENNet/MoPENet)
            raw, hidden = stack(held["observation"], return_hidden=True)
            expert_actions = net._squash(raw)
        parts = []
        for i, col in enumerate(stack.columns):
            err = float((expert_actions[:, i] - held["action"]).pow(2).sum(-1).mean())
            w = col[-1].weight
            own = (hidden[:, i * width:(i + 1) * width] @ w[:, i * width:].T).norm(dim=-1)
            lat = (hidden[:, : i * width] @ w[:, : i * width].T).norm(dim=-1) if i else torch.zeros_like(own)
            share = float((lat / (lat + own).clamp_min(1e-8)).mean())
            parts.append(f"column {i} MSE {err:.4f}, laterals' share {share:.2f}")
        trained = "trained" if res["tasks"].index(scenario) <= int(task) else "not yet trained"
        print(f"  {scenario} ({trained}, {len(held)} held-out states): " + "; ".join(parts), flush=True)


def reroute(run: str, task: str, block: str, episodes: str, *overrides: str) -> None:
    """A finished run's policy after ``task``, rebuilt with policy ``overrides`` that act only at test time
    (e.g. ``policy.route_threshold=0.2``), on every evaluation scenario: ``test``, the first ``episodes`` of
    the episodes that row evaluated, beside their recorded outcomes; ``validation``, the held-out seeds
    from offset 400 (a block no run evaluates on by default). Prints one line per scenario."""
    from mope.envs.scenarios import scenario_from_config
    from mope.eval import EpisodeRunner
    from mope.stream_steps import PolicyActor

    run_dir, n = Path(run), int(episodes)
    if block not in ("test", "validation"):
        sys.exit(f"reroute: block must be test or validation, got {block!r}")
    res = json.loads((run_dir / "results.json").read_text())
    cfg = run_config(run_dir, *overrides)
    state = load_checkpoint(run_dir / "checkpoints" / f"task_{int(task)}.pt")
    policy = restore_policy(cfg, state["policy"], run_dir)
    policy.eval()
    method = make_method(cfg)
    method.load_state_dict(state["method"])
    env_cfg = {k: v for k, v in cfg.env.items() if k != "backend"}
    played = json.loads((run_dir / f"episodes_task_{int(task)}.json").read_text()) if block == "test" else {}
    for scenario in res["eval_scenarios"]:
        spec = scenario_from_config(cfg, scenario)
        recorded = episode_outcomes(played[scenario]) if block == "test" else {}
        seeds = list(recorded)[:n] if block == "test" else [spec.eval_seeds.start + 400 + i for i in range(n)]
        with EpisodeRunner(res["backend"], env_cfg, 0) as runner:
            results = runner.run(PolicyActor(policy, method), [(spec, s) for s in seeds], progress=False)
        wins = sum(r.success for r in results)
        line = f"{run_dir} task {task} {scenario} [{block}] {' '.join(overrides) or '(as run)'}: success {wins}/{len(seeds)}"
        if block == "test":
            line += f"; the row recorded {sum(recorded[s] for s in seeds)}/{len(seeds)} on the same episodes"
        print(line, flush=True)


def crashes(driver: str, scenario: str, episodes: str, *overrides: str) -> None:
    """Who hit whom: ``driver`` (a policy.pt, or ``gap_acceptance`` / ``scripted`` for the scripted
    driver) plays ``episodes`` held-out highway-env episodes of ``scenario``; for every crash, the
    other vehicle's offset in the ego's frame (rear: behind the ego's centre), both speeds, and
    whether that vehicle was on the ego's lane segment one second (policy steps) before. Prints a
    line per crash and the counts."""
    import numpy as np

    from mope.envs.factory import make_gym_env
    from mope.envs.scenarios import scenario_from_config
    from mope.envs.yielding import GapAcceptance
    from mope.experts.labelers import Labeler

    cfg = compose(["env=highway", f"scenario={scenario}", *overrides])
    spec = scenario_from_config(cfg)
    env_cfg = {k: v for k, v in cfg.env.items() if k != "backend"}
    expert = None if driver in ("gap_acceptance", "scripted") else Labeler(driver)
    rule = GapAcceptance() if driver == "gap_acceptance" else None
    env = make_gym_env(spec, backend="highway", split="eval", env_cfg=env_cfg)
    kinds: dict[str, int] = {}
    wins = 0
    for i in range(int(episodes)):
        seed = spec.eval_seeds.start + i
        obs, info = env.reset(seed=seed, options={"scenario_seed": seed})
        u = env.unwrapped
        lanes: list[dict] = []  # per step: vehicle id -> lane index
        for _ in range(spec.horizon):
            o = np.asarray(obs, dtype=np.float32)[None]
            a = expert.act(o, [0])[0] if expert is not None else u.scripted_action(gap_acceptance=rule)
            lanes.append({id(v): v.lane_index for v in u.core.road.vehicles})
            obs, _, terminated, truncated, info = env.step(a)
            if terminated or truncated:
                break
        wins += bool(info.get("success"))
        if not info.get("crash"):
            continue
        ego = u.ego
        others = [v for v in u.core.road.vehicles if v is not ego and v.crashed] or \
            sorted((v for v in u.core.road.vehicles if v is not ego), key=lambda v: np.linalg.norm(v.position - ego.position))[:1]
        for v in others:
            d = v.position - ego.position
            lon = float(d @ np.array([np.cos(ego.heading), np.sin(ego.heading)]))
            before = lanes[max(len(lanes) - 1 - int(round(1.0 / u.dt)), 0)]
            same = before.get(id(v)) == before.get(id(ego))
            kind = ("rear" if lon < 0 else "front") + (", same segment 1 s before" if same else ", other segment 1 s before")
            kinds[kind] = kinds.get(kind, 0) + 1
            print(f"seed {seed}: {kind}: offset {lon:+.1f} m, ego {ego.speed:.1f} m/s on {ego.lane_index}, "
                  f"other {v.speed:.1f} m/s on {v.lane_index}", flush=True)
    env.close()
    print(f"{driver} on highway-env {scenario}, {episodes} held-out episodes: success {wins}; crashes by kind {kinds}", flush=True)


def anchor(scenario: str, driver: str, episodes: str, *policies: str) -> None:
    """How far actors are from a driver on the driver's own states: ``driver`` (``gap_acceptance``,
    the demonstrator a BC term pulls to, or a policy.pt, e.g. the warm start, whose deterministic
    actor drives) drives ``episodes`` train episodes of MetaDrive ``scenario`` (the expert trainer's
    demonstration seeds for seed 0; the successful ones are kept); per policy.pt, the mean signed
    difference (actor − driver) of each action dimension on those states, the mean |difference| and
    the raw BC error (mean squared difference summed over dimensions, as ``loss_bc`` before its weight)."""
    from mope.experts.checkpoint import load_policy
    from mope.experts.demos import scripted_demonstrations
    from mope.experts.sac import ExpertPolicy
    from mope.experts.trainer import DEMO_SEED_OFFSET
    from mope.envs.yielding import GapAcceptance

    cfg = compose(["env=metadrive", f"scenario={scenario}"])
    scripted = driver == "gap_acceptance"
    demos, stats = scripted_demonstrations(cfg, int(episodes), DEMO_SEED_OFFSET, successful_only=True,
                                           policy_path=None if scripted else driver,
                                           gap_acceptance=GapAcceptance() if scripted else None)
    obs, act = demos.get("observation"), demos.get("action")
    print(f"{driver} demonstrations: {stats['frames']} states of {stats['kept_episodes']} successful episodes "
          f"(of {episodes}, success {stats['success']:.2f})", flush=True)
    for path in policies:
        net = ExpertPolicy(load_policy(path)[0], noise_std=0.0).eval()
        with torch.no_grad():
            mean = net(obs)[1]
        d = mean - act
        print(f"{path}: actor - driver per dimension {[round(float(x), 3) for x in d.mean(0)]}, "
              f"mean |.| {[round(float(x), 3) for x in d.abs().mean(0)]}, raw BC error {float(d.pow(2).sum(-1).mean()):.4f}",
              flush=True)


def bias(policy: str, scenario: str, episodes: str, *offsets: str) -> None:
    """How fragile a driver is: ``policy`` (a policy.pt's deterministic actor) plays the first
    ``episodes`` held-out MetaDrive episodes of ``scenario`` with a constant offset added to its
    actions (each ``steer:accel``, e.g. ``0:0`` ``-0.03:0.04``; clipped to [-1, 1]). Prints the
    success and out-of-road counts per offset."""
    import numpy as np

    from mope.envs.factory import make_gym_env
    from mope.envs.scenarios import scenario_from_config
    from mope.experts.labelers import Labeler

    cfg = compose(["env=metadrive", f"scenario={scenario}"])
    spec = scenario_from_config(cfg)
    env_cfg = {k: v for k, v in cfg.env.items() if k != "backend"}
    actor = Labeler(policy)
    env = make_gym_env(spec, backend="metadrive", split="eval", env_cfg=env_cfg)
    for spec_offset in offsets:
        offset = np.array([float(x) for x in spec_offset.split(":")], dtype=np.float32)
        wins = off_road = 0
        for i in range(int(episodes)):
            seed = spec.eval_seeds.start + i
            obs, info = env.reset(seed=seed, options={"scenario_seed": seed})
            for _ in range(spec.horizon):
                a = np.clip(actor.act(np.asarray(obs, dtype=np.float32)[None], [0])[0] + offset, -1.0, 1.0)
                obs, _, terminated, truncated, info = env.step(a)
                if terminated or truncated:
                    break
            wins += bool(info.get("success"))
            off_road += bool(info.get("out_of_road"))
        print(f"{policy} on {scenario}, offset {spec_offset}: success {wins}/{episodes}, out of road {off_road}", flush=True)
    env.close()


def urban(driver: str, episodes: str, *overrides: str) -> None:
    """Where a driver fails on MetaDrive's ``urban``: ``driver`` (``routed``, the shipped experts each
    driving its own block, as the case-generalization labeler, where ``<kind>=<policy.pt>`` arguments
    replace a kind's expert; or one policy.pt) plays the first
    ``episodes`` held-out urban seeds. Per episode: the outcome, length, route completion and the
    blocks driven in order (the env's ``segment`` info, with the steps spent on each); then the
    failures counted by outcome and the block they ended on."""
    from collections import Counter
    from itertools import groupby

    from mope.config import to_container
    from mope.eval import EpisodeRunner, eval_jobs
    from mope.envs.layout import OUTCOME_KEYS
    from mope.envs.scenarios import scenario_from_config
    from mope.experts.labelers import ExpertActor, RoutedLabeler, shipped_paths
    from mope.experts.checkpoint import load_policy

    # `<kind>=<policy.pt>` arguments replace that kind's shipped expert in the routed driver.
    swaps = dict(o.split("=", 1) for o in overrides if o.split("=", 1)[0] in SCENARIOS)
    cfg = compose(["env=metadrive", "scenario=urban", *(o for o in overrides if o.split("=", 1)[0] not in SCENARIOS)])
    spec = scenario_from_config(cfg)
    env_cfg = to_container(cfg.env)
    backend = env_cfg.pop("backend")
    if driver == "routed":
        actor = RoutedLabeler({**shipped_paths(backend, SCENARIOS, "driver"), **swaps}, key="driver")
    else:
        actor = ExpertActor(load_policy(driver)[0])
    with EpisodeRunner(backend, env_cfg, 0) as runner:
        results = runner.run(actor, eval_jobs([spec], int(episodes)), record_observations=True, desc=f"{driver} on urban")
    ends: Counter = Counter()
    for r in results:
        outcome = next((k for k in OUTCOME_KEYS if getattr(r, k)), "other")
        blocks = " → ".join(f"{k}:{len(list(g))}" for k, g in groupby(r.segments or []))
        last = (r.segments or [None])[-1]
        if outcome != "success":
            ends[(outcome, last)] += 1
        print(f"seed {r.scenario_seed}: {outcome}, {r.length} steps, route {r.route_completion:.2f}; {blocks}", flush=True)
    wins = sum(r.success for r in results)
    print(f"{driver} on MetaDrive urban, {episodes} held-out episodes: success {wins}; failures by (outcome, last block) "
          f"{dict(ends.most_common())}", flush=True)


def roundabout(driver: str, eval_json: str, cap_kmh: str = "0", smallest: str = "50", *overrides: str) -> None:
    """Where a MetaDrive roundabout driver fails, by ring size: each quote seed of ``eval_json``
    (an ``expert_eval``/``expert_select`` file with ``episodes_detail``) is reset once to read its
    ``Roundabout`` block config (ring radius, exit arcs) and exit; its outcome there is tabulated by
    quarter of ring radius and by exit. With ``cap_kmh`` > 0, ``driver`` (a policy.pt) then plays the
    ``smallest`` smallest-ring seeds twice, a fresh simulator per episode: as it is, and with its
    acceleration cut to 0 (to −0.3 above cap + 3 km/h) while on a roundabout road above ``cap_kmh``;
    prints both outcome counts and the paired changes (a causal check of "too fast for the ring")."""
    from collections import Counter

    import numpy as np

    from mope.config import to_container
    from mope.envs.layout import OUTCOME_KEYS
    from mope.envs.metadrive_backend import MetaDriveDrivingEnv
    from mope.envs.scenarios import scenario_from_config
    from mope.experts.checkpoint import load_policy
    from mope.experts.labelers import ExpertActor

    cfg = compose(["env=metadrive", "scenario=roundabout", *overrides])
    spec = scenario_from_config(cfg)
    env_cfg = to_container(cfg.env)
    env_cfg.pop("backend")
    detail = json.loads(Path(eval_json).read_text())["episodes_detail"]
    outcome = lambda e: next((k for k in OUTCOME_KEYS if e.get(k)), "timeout")  # noqa: E731
    env = MetaDriveDrivingEnv(spec, "eval", env_cfg)
    rows = []
    for e in detail:
        env.reset(options={"scenario_seed": e["seed"]})
        block = env._env.current_map.blocks[-1].get_config()
        rows.append({"seed": e["seed"], "out": outcome(e), "exit": str(env._env.agent.navigation.checkpoints[-1]),
                     "ring": float(block["inner_radius"]), "arc": float(block["exit_radius"])})
    env.close()
    rows.sort(key=lambda r: r["ring"])
    n = len(rows)
    for q in range(4):
        part = rows[q * n // 4:(q + 1) * n // 4]
        c = Counter(r["out"] for r in part)
        print(f"ring {part[0]['ring']:.1f}-{part[-1]['ring']:.1f} m (exit arcs {min(r['arc'] for r in part):.1f}-"
              f"{max(r['arc'] for r in part):.1f} m): {len(part)} episodes, " +
              ", ".join(f"{k} {c[k] / len(part):.2f}" for k in ("success", "out_of_road", "crash", "timeout")), flush=True)
    for ex in sorted({r["exit"] for r in rows}):
        part = [r for r in rows if r["exit"] == ex]
        print(f"exit {ex}: {len(part)} episodes, success {sum(r['out'] == 'success' for r in part) / len(part):.2f}")
    if float(cap_kmh) <= 0:
        return
    actor = ExpertActor(load_policy(driver)[0])

    def play(seed: int, cap: float) -> str:
        env = MetaDriveDrivingEnv(spec, "eval", env_cfg)
        obs, info = env.reset(options={"scenario_seed": seed})
        for _ in range(spec.horizon):
            a = actor.act(np.asarray(obs, dtype=np.float32)[None], [0])[0].copy()
            v = env._env.agent
            if cap > 0 and ("O" in v.lane_index[0] or "O" in v.lane_index[1]) and v.speed_km_h > cap:
                a[1] = min(a[1], 0.0 if v.speed_km_h < cap + 3 else -0.3)
            obs, _, terminated, truncated, info = env.step(a)
            if terminated or truncated:
                break
        env.close()
        return outcome(info)

    seeds = [r["seed"] for r in rows[: int(smallest)]]
    free = {s: play(s, 0.0) for s in seeds}
    capped = {s: play(s, float(cap_kmh)) for s in seeds}
    print(f"{len(seeds)} smallest rings, as it drives: {dict(Counter(free.values()))}; capped at {cap_kmh} km/h on the "
          f"roundabout: {dict(Counter(capped.values()))}; paired changes "
          f"{dict(Counter((free[s], capped[s]) for s in seeds if free[s] != capped[s]))}", flush=True)


COMMANDS = {"anchor": anchor, "bias": bias, "crashes": crashes, "imitation": imitation, "reroute": reroute, "shared-start": shared_start, "start-lanes": start_lanes, "oracle-route": oracle_route, "route-trace": route_trace, "columns": columns, "handover": handover, "smoothness": smoothness, "recogniser": recogniser, "gate": gate, "offline-vs-closed": offline_vs_closed,
            "heldout": heldout, "urban": urban, "roundabout": roundabout,
            "ewc-anatomy": ewc_anatomy, "dead-units": dead_units,
            "ewc-floor": ewc_floor}

if __name__ == "__main__":
    if len(sys.argv) < 3 or sys.argv[1] not in COMMANDS:
        sys.exit(__doc__)
    COMMANDS[sys.argv[1]](*sys.argv[2:])
