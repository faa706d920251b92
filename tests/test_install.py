"""The installed environment is the pinned one, and both simulators live in it together."""

import re
import subprocess
import sys
import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest

PYPROJECT = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())
PINS = [re.match(r"^([A-Za-z0-9_.\-]+)==([^;\s]+)$", d) for d in
        PYPROJECT["project"]["dependencies"] + PYPROJECT["project"]["optional-dependencies"]["dev"]]


def test_every_dependency_is_pinned():
    assert all(PINS), [d for d, m in zip(PYPROJECT["project"]["dependencies"], PINS) if not m]


@pytest.mark.parametrize("name,pinned", [m.groups() for m in PINS if m])
def test_installed_version_is_the_pinned_one(name, pinned):
    installed = version(name)
    assert installed.split("+")[0] == pinned, f"{name} {installed} installed, pyproject.toml pins {pinned}"


def test_metadrive_and_highway_env_import_in_one_process():
    """MetaDrive brings pygame and highway-env pygame-ce; both write the `pygame/` folder."""
    code = ("import os; os.environ['SDL_VIDEODRIVER']='dummy'\n"
            "import metadrive, highway_env, pygame, gymnasium as gym\n"
            "from metadrive.envs.metadrive_env import MetaDriveEnv\n"
            "env = gym.make('highway-v0'); env.reset(seed=0); env.close()\n"
            "pygame.init(); print('OK', pygame.version.ver)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("OK")
