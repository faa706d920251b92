"""The continual loop end to end on MetaDrive (tiny budgets), its results, resume and the actor."""

import json

import numpy as np
import pytest
import torch

from mope.config import ConfigError, compose
from mope.continual import run_continual
from mope.eval import EpisodeResult
from mope.stream_steps import PolicyActor

TASKS = ["intersection", "circular", "roundabout"]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """One MetaDrive dataset root for the module: every run below draws the same tiny datasets (same stand-in
    experts, sizes and seeds), so each scenario's is collected once and later runs load it, as a sweep's jobs do.
    Loading a cached dataset gives the same results as collecting it
    (``tests/test_reliability.py::test_same_seed_same_results_whether_or_not_the_datasets_were_cached``)."""
    return tmp_path_factory.mktemp("metadrive_data")


def tiny(tmp_path, experts, *overrides, data=None):
    return compose([
        "stage=continual", "~logger", f"continual.out_dir={tmp_path / 'run'}", f"dataset.root={data or tmp_path / 'data'}",
        f"dataset.expert={experts}/${{scenario}}/policy.pt", "dataset.transitions=150", "dataset.only_success=false",
        "continual.steps_per_task=30", "continual.batch_size=64", "continual.eval.episodes=2",
        "continual.eval.num_workers=0", "continual.progress=false", "continual.log_every=10",
        "policy.hidden_sizes=[32,32]", "replay.history_size=100", *overrides])


@pytest.mark.slow  # the longest default test (~150 s); MetaDrive streams stay in the default run through the resume tests below
def test_mope_stream_writes_matrices_gates_and_checkpoints(tmp_path, random_experts, datasets):
    cfg = tiny(tmp_path, random_experts, data=datasets)
    res = run_continual(cfg, tmp_path / "hydra")
    R = np.array(res["matrices"]["success"], dtype=float)
    assert R.shape == (3, 3) and res["complete"]
    assert np.all((R >= 0) & (R <= 1))
    crash = np.array(res["matrices"]["crash"], dtype=float)
    assert np.all((crash >= 0) & (crash <= 1))
    # MoPE grew one expert per task: the gate of the evaluation after task t has t + 1 weights.
    for name in TASKS:
        sizes = [len(g["weights"]) for g in res["gates"][name]]
        assert sizes == [1, 2, 3]
        assert all(abs(sum(g["weights"]) - 1) < 1e-6 for g in res["gates"][name])
    out = tmp_path / "run"
    assert json.loads((out / "results.json").read_text())["complete"]
    assert (out / "success_matrix.csv").read_text().splitlines()[0] == "after_task,intersection,circular,roundabout"
    assert all((out / "checkpoints" / f"task_{t}.pt").is_file() for t in range(3))
    assert [s["task"] for s in res["task_stats"]] == TASKS
    assert res["initial"] is not None and len(res["initial"]["success"]) == 3


@pytest.mark.parametrize("method", ["er", "joint", "ewc"])
def test_rerun_after_a_kill_resumes_at_the_first_unfinished_task(tmp_path, random_experts, datasets, capsys, method):
    """ER and joint sample earlier tasks' data during later tasks: their replay state must resume too."""
    cfg = tiny(tmp_path, random_experts, f"method={method}", "tasks.order=[intersection,circular]",
               "continual.eval.initial=false", data=datasets)
    full = run_continual(cfg, tmp_path / "hydra")
    (tmp_path / "run" / "checkpoints" / "task_1.pt").unlink()  # as if killed during the last task
    resumed = run_continual(cfg, tmp_path / "hydra")
    assert "resuming" in capsys.readouterr().out
    assert resumed["matrices"] == full["matrices"]
    assert [s["loss_bc"] for s in resumed["task_stats"]] == [s["loss_bc"] for s in full["task_stats"]]


def test_a_changed_config_does_not_resume_into_an_old_folder(tmp_path, random_experts, datasets):
    run_continual(tiny(tmp_path, random_experts, "tasks.order=[circular]", data=datasets), tmp_path / "hydra")
    with pytest.raises(ConfigError, match="different config"):
        run_continual(tiny(tmp_path, random_experts, "tasks.order=[circular]", "continual.lr=0.5", data=datasets),
                      tmp_path / "hydra")


@pytest.mark.parametrize("override,key", [
    ("tasks.order=[intersection,highway]", "tasks.order"),
    ("tasks.order=[circular,circular]", "tasks.order"),
    ("continual.steps_per_task=0", "continual.steps_per_task"),
    ("continual.eval.scenarios=[nowhere]", "continual.eval.scenarios"),
    # the imitation levers (tests/test_training_levers.py)
    ("continual.validation.fraction=1.5", "continual.validation.fraction"),
    ("continual.lr_schedule=linear", "continual.lr_schedule"),
    ("continual.validation.keep_best=true", "continual.validation.keep_best"),
    ("continual.validation.tasks=all", "continual.validation.tasks"),
    ("continual.dagger.rounds=-1", "continual.dagger.rounds"),
    ("continual.dagger.episodes=0", "continual.dagger.episodes"),
])
def test_bad_continual_config_names_the_key(tmp_path, random_experts, override, key):
    with pytest.raises(ConfigError, match=f"`{key}`"):
        run_continual(tiny(tmp_path, random_experts, override), tmp_path / "hydra")


def test_policy_actor_records_gates_and_feeds_the_method():
    from mope.methods import make_method
    from mope.modules import make_policy

    policy = make_policy("mope", 8, 2, hidden_sizes=[4])
    policy.module.add_expert()
    seen = []

    class Spy(type(make_method("mope"))):
        def observe_episode(self, return_, slot=0):
            seen.append((return_, slot))

    actor = PolicyActor(policy, Spy())
    actor.begin_episode(3)
    a = actor.act(np.random.rand(1, 8).astype(np.float32), [3])
    assert a.shape == (1, 2) and np.all(np.abs(a) <= 1)
    result = EpisodeResult("x", 0, True, False, False, False, 1.5, 1, 1.0)
    actor.end_episode(3, result)
    assert seen == [(1.5, 3)]
    assert len(result.extra["gate_weights"]) == 2 and abs(sum(result.extra["gate_weights"]) - 1) < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("method", ["finetune", "joint", "er", "ewc", "owl", "pen", "mope"])
def test_smoke_every_method_end_to_end_on_metadrive(tmp_path, random_experts, datasets, method):
    """Smoke run: each method through the whole stream with tiny budgets (checks it runs, not how well)."""
    res = run_continual(tiny(tmp_path, random_experts, f"method={method}", "continual.eval.initial=false",
                             data=datasets), tmp_path / "hydra")
    assert res["complete"] and res["method"] == method
    assert np.array(res["matrices"]["success"], dtype=float).shape == (3, 3)
