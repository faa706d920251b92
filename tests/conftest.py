"""Shared fixtures. MetaDrive allows one engine per process: every MetaDrive env a test builds
is closed by the `md_env` fixture before the next one starts."""

import os

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def write_toy_expert(path):
    """Writes a hand-set toy "expert" policy.pt to ``path`` (action = tanh(-2 d): it drives to the
    target with no training; its scale is small) and returns the path."""
    import torch
    from torchrl.data import Bounded

    from mope.experts.checkpoint import save_policy
    from mope.experts.sac import make_actor

    spec = Bounded(-1.0, 1.0, shape=(1,))
    actor = make_actor(4, spec, [2])
    mlp = actor.module[0].module[0]
    with torch.no_grad():
        for p in mlp.parameters():
            p.zero_()
        mlp[0].weight[0, 0], mlp[0].weight[1, 0] = 1.0, -1.0  # relu(d), relu(-d)
        mlp[2].weight[0, 0], mlp[2].weight[0, 1] = -2.0, 2.0  # loc = -2 d
        mlp[2].bias[1] = -5.0  # small scale
    save_policy(path, actor, obs_dim=4, action_low=spec.space.low, action_high=spec.space.high, hidden=[2],
                activation="relu", config={}, frames=0)
    return path


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    """One torch thread, as runs use (``num_threads: 1``): the networks here gain nothing from
    two, and two threads on a shared 2-core machine can run many times slower."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def md_env():
    """Builds MetaDrive gym envs through make_gym_env and closes them at teardown."""
    from mope.envs import make_gym_env

    made = []

    def make(scenario="intersection", **kwargs):
        for env in made:
            env.close()
        made.clear()
        env = make_gym_env(scenario, backend="metadrive", **kwargs)
        made.append(env)
        return env

    yield make
    for env in made:
        env.close()


#: The scenarios that get a stand-in expert (the paper's task stream).
_EXPERT_SCENARIOS = ["intersection", "circular", "roundabout"]


@pytest.fixture(scope="session")
def random_experts(tmp_path_factory):
    """Untrained SAC actors saved as this scenario's expert policy.pt (the loop only needs their data)."""
    import torch
    from torchrl.data import Bounded

    from mope.experts.checkpoint import save_policy
    from mope.experts.sac import make_actor

    root = tmp_path_factory.mktemp("experts")
    spec = Bounded(-1.0, 1.0, shape=(2,))
    for k, name in enumerate(_EXPERT_SCENARIOS):
        torch.manual_seed(k)
        actor = make_actor(259, spec, [32])
        save_policy(root / name / "policy.pt", actor, obs_dim=259, action_low=spec.space.low,
                    action_high=spec.space.high, hidden=[32], activation="relu", config={}, frames=0)
    return root


# ------------------------------------------------------------ tiny toy-env runs (tests compose them)
def toy(root, expert, *overrides: str, data=None):
    """A tiny continual run on the toy env (compose it, then ``mope.run.run`` it as ``train.py`` does);
    later ``overrides`` replace earlier values."""
    from mope.config import compose

    return compose([
        "stage=continual", "env=toy", "~logger", f"continual.out_dir={root / 'run'}",
        f"dataset.root={data or root / 'data'}", f"dataset.expert={expert}", "dataset.transitions=120",
        "continual.steps_per_task=30", "continual.batch_size=32", "continual.eval.episodes=3",
        "continual.eval.num_workers=0", "continual.progress=false", "continual.log_every=10",
        "policy.hidden_sizes=[16,16]", "replay.history_size=50", f"+run_dir={root / 'hydra'}", *overrides])


def toy_case(root, expert, *overrides: str):
    """A tiny case-generalization run on the toy env (the toy expert labels)."""
    from mope.config import compose

    return compose([
        "+experiment=case_generalization", "env=toy", "~logger", "method=mope", f"continual.out_dir={root / 'run'}",
        f"dataset.root={root / 'data'}", f"dataset.expert={expert}", "dataset.transitions=120",
        "tasks.order=[intersection]", "continual.steps_per_task=20", "continual.batch_size=32",
        "continual.eval.episodes=2", "continual.eval.num_workers=0", "continual.eval.initial=false",
        "continual.progress=false", "continual.log_every=10", "policy.hidden_sizes=[16,16]",
        "replay.history_size=50", f"case_generalization.labeler={expert}", "case_generalization.iterations=2",
        "case_generalization.eval_episodes=3", "case_generalization.probe_episodes=4",
        "case_generalization.num_workers=0", "case_generalization.renders=0", f"+run_dir={root / 'hydra'}",
        *overrides])
