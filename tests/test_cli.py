"""The command line: Hydra's -m flag may come after the overrides (the README's sweep command)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_flags_first_moves_multirun_before_the_overrides():
    sys.path.insert(0, str(ROOT))
    try:
        from train import flags_first
    finally:
        sys.path.remove(str(ROOT))
    argv = ["train.py", "+experiment=scenario_adaptation", "-m", "seed=0,1,2"]
    assert flags_first(argv) == ["train.py", "-m", "+experiment=scenario_adaptation", "seed=0,1,2"]
    assert flags_first(["train.py", "stage=demo"]) == ["train.py", "stage=demo"]
    assert flags_first(["train.py", "--cfg", "job", "--multirun"]) == ["train.py", "--multirun", "--cfg", "job"]


def test_sweep_command_with_the_flag_after_an_override_launches_its_jobs(tmp_path):
    """`python train.py +experiment=scenario_adaptation -m seed=0,1 method=mope,pen` launches 4 jobs
    (each stops at once on a wrong stage, so nothing trains)."""
    out = subprocess.run(
        [sys.executable, "train.py", "+experiment=scenario_adaptation", "-m", "seed=0,1", "method=mope,pen",
         "stage=nope", f"hydra.sweep.dir={tmp_path}"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    text = out.stdout + out.stderr
    assert "unrecognized arguments" not in text
    assert "Launching 4 jobs" in text, text[-2000:]
    assert "config key `stage`" in text


def test_a_non_standard_start_method_is_replaced_before_workers_start(monkeypatch):
    """Inside a joblib (loky) worker the global start method is 'loky', which spawned children
    cannot set: the evaluation workers would die at start-up."""
    import multiprocessing as mp

    from mope import eval as ev

    calls = []
    monkeypatch.setattr(mp, "get_start_method", lambda allow_none=False: "loky")
    monkeypatch.setattr(mp, "set_start_method", lambda method, force=False: calls.append((method, force)))
    ev.ensure_standard_start_method()
    assert calls == [("spawn", True)]
    calls.clear()
    monkeypatch.setattr(mp, "get_start_method", lambda allow_none=False: "fork")
    ev.ensure_standard_start_method()
    assert calls == []
