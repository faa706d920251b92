"""Shared fixtures. MetaDrive allows one engine per process: every MetaDrive env a test builds
is closed by the `md_env` fixture before the next one starts."""

import os

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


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
