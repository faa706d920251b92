"""Reliability (issue 15): no code from data files, seeds independent of the dataset cache, no
silent wrong results, one run per folder, the resume path, one-line errors at start-up.

Most tests run the continual loop and case generalization on the toy env (a run takes ~2 s); the
bad-input cases and their messages are listed in docs/bad-inputs.md.
"""

from __future__ import annotations

import json
import os
import pickle
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from conftest import toy, toy_case, write_toy_expert
from mope.config import CONF_DIR, compose
from mope.errors import CheckpointError, ConfigError, DatasetError, LockError, TrainingError
from mope.methods import method_classes
from mope.run import run

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def toy_expert(tmp_path_factory):
    """A hand-set toy "expert" (action = tanh(-2 d)): it drives to the target, no training."""
    return write_toy_expert(tmp_path_factory.mktemp("toy_expert") / "policy.pt")


def untimed(results: dict) -> dict:
    """A results record without wall-clock or CPU-time figures and without the folder it was written to."""
    out = json.loads(json.dumps(results))
    for s in out.get("task_stats", []):
        for key in [k for k in s if k.endswith("seconds") or k == "samples_per_s"]:
            s.pop(key)
    for it in [*out.get("iterations", []), out.get("labeler_eval") or {}]:
        for s in (it, it.get("train_stats") or {}):
            for key in [k for k in s if k.endswith("seconds") or k == "samples_per_s"]:
                s.pop(key)
    out.get("stream", {}).pop("results", None)  # the stream's path
    return out


class Payload:
    """Unpickling this creates ``marker``: the stand-in for code planted in a results folder."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def plant(path: Path, marker: Path) -> None:
    """Writes a pickle at ``path`` that would create ``marker`` if it were unpickled, and proves it would."""
    torch.save({"format": "anything", "policy": Payload(marker)}, path)
    torch.load(path, weights_only=False)  # the payload is live: the full unpickler runs it
    assert marker.exists()
    marker.unlink()


# --------------------------------------------------------------------- 1. no code from data files
def test_a_planted_continual_checkpoint_is_refused_and_not_run(tmp_path, toy_expert):
    cfg = toy(tmp_path, toy_expert, "tasks.order=[intersection,circular]")
    run(cfg)
    ckpt = tmp_path / "run" / "checkpoints"
    (ckpt / "task_1.pt").unlink()
    marker = tmp_path / "PWNED"
    plant(ckpt / "task_0.pt", marker)
    with pytest.raises(CheckpointError, match=r"task_0\.pt was refused.*could run code"):
        run(cfg)
    assert not marker.exists()


@pytest.mark.parametrize("target", ["iter", "W"])
def test_planted_case_generalization_files_are_refused_and_not_run(tmp_path, toy_expert, target):
    cfg = toy_case(tmp_path, toy_expert)
    run(cfg)
    out = tmp_path / "run"
    (out / "checkpoints" / "iter_2.pt").unlink()  # the rerun resumes at iteration 2
    path = out / "checkpoints" / "iter_1.pt" if target == "iter" else out / "datasets" / "W_1.pt"
    marker = tmp_path / "PWNED"
    plant(path, marker)
    with pytest.raises(CheckpointError, match=rf"{path.name} was refused"):
        run(cfg)
    assert not marker.exists()


def expert_cfg(root: Path, *overrides: str):
    return compose(["stage=expert", "env=toy", "~logger", f"expert.out_dir={root / 'expert'}", f"+run_dir={root}",
                    "expert.progress_bar=false", "expert.hidden=[16,16]", "expert.frames_per_batch=50",
                    "expert.warmup_frames=100", "expert.log_every_frames=100", "expert.frames=300",
                    "expert.checkpoint_every_frames=200", "expert.eval.episodes=0", "expert.batch_size=32", *overrides])


def test_expert_buffer_is_tensors_only_and_a_planted_one_is_refused(tmp_path):
    run(expert_cfg(tmp_path))
    buf = tmp_path / "expert" / "checkpoint" / "buffer"
    assert sorted(p.name for p in buf.iterdir()) == ["buffer.pt"]
    torch.load(buf / "buffer.pt", weights_only=True)  # plain data
    marker = tmp_path / "PWNED"
    plant(buf / "buffer.pt", marker)
    with pytest.raises(CheckpointError, match=r"buffer\.pt was refused"):
        run(expert_cfg(tmp_path, "expert.frames=400"))  # more frames: it resumes, reading the buffer
    assert not marker.exists()


def test_a_torchrl_layout_buffer_resumes_without_opening_its_pickles(tmp_path):
    """Checkpoints from before the tensor-only buffer (TorchRL's dumps) still load, and their
    prefetch.pkl is never unpickled."""
    from mope.experts.buffer_io import load_buffer
    from mope.experts.trainer import make_replay_buffer

    ex = compose(["expert.buffer_size=50", "expert.batch_size=8"]).expert
    rb = make_replay_buffer(ex)
    items = TensorDict(observation=torch.randn(70, 3), next=TensorDict(reward=torch.randn(70, 1), batch_size=[70]),
                       batch_size=[70])
    rb.extend(items)  # wraps around: the cursor matters
    rb.dumps(tmp_path / "buffer")
    marker = tmp_path / "PWNED"
    with open(tmp_path / "buffer" / "prefetch.pkl", "wb") as f:
        pickle.dump(Payload(marker), f)
    other = make_replay_buffer(ex)
    load_buffer(other, tmp_path / "buffer")
    assert not marker.exists()
    assert len(other) == len(rb) == 50
    assert other.writer.state_dict()["_cursor"] == rb.writer.state_dict()["_cursor"] == 20
    assert torch.equal(other.storage[:]["observation"], rb.storage[:]["observation"])
    assert torch.equal(other.storage[:]["next", "reward"], rb.storage[:]["next", "reward"])


def test_an_expert_checkpointed_by_torchrl_dumps_resumes(tmp_path, monkeypatch):
    """An expert run from before the tensor-only buffer (its checkpoint written by TorchRL's dumps,
    a prefetch.pkl planted beside it) resumes with the new code, and the pickle is never opened."""
    import mope.experts.trainer as trainer

    monkeypatch.setattr(trainer, "save_buffer", lambda rb, folder: rb.dumps(folder))
    run(expert_cfg(tmp_path))
    buf = tmp_path / "expert" / "checkpoint" / "buffer"
    assert (buf / "storage").is_dir() and not (buf / "buffer.pt").exists()
    marker = tmp_path / "PWNED"
    with open(buf / "prefetch.pkl", "wb") as f:
        pickle.dump(Payload(marker), f)
    monkeypatch.undo()
    result = run(expert_cfg(tmp_path, "expert.frames=400"))
    assert result["frames"] == 400 and not marker.exists()
    assert (buf / "buffer.pt").is_file()  # re-checkpointed in the new format


def test_no_module_loads_torch_files_with_the_full_unpickler():
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in (ROOT / "mope").rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines(), 1) if "weights_only=False" in line]
    assert hits == []


def test_safe_io_round_trips_method_state_and_refuses_unknown_objects(tmp_path):
    import numpy as np

    from mope import safe_io
    from mope.cl_baselines.owl import OWL, ExpWeights

    owl = OWL(seed=4)
    owl.bandit = ExpWeights(3, seed=4)
    owl.bandit.update(1.0)
    state = {"method": owl.state_dict(), "arr": np.arange(5.0), "gen": np.random.default_rng(2),
             "t": (1, {"a": torch.ones(2)})}
    safe_io.save(tmp_path / "s.pt", state)
    back = safe_io.load(tmp_path / "s.pt")
    restored = OWL()
    restored.load_state_dict(back["method"])
    assert isinstance(restored.bandit, ExpWeights)
    assert np.array_equal(restored.bandit.log_weights, owl.bandit.log_weights) and restored.seed == 4
    # its generator state came back too
    assert [restored.bandit.sample() for _ in range(20)] == [owl.bandit.sample() for _ in range(20)]
    assert back["gen"].random() == state["gen"].random() and np.array_equal(back["arr"], state["arr"])
    assert torch.equal(back["t"][1]["a"], torch.ones(2))
    # objects are not saved, not even a method's own classes: state_dict gives plain data
    with pytest.raises(TypeError, match=r"checkpoint\.b: a mope\.cl_baselines\.owl\.ExpWeights"):
        safe_io.save(tmp_path / "obj.pt", {"b": owl.bandit})
    with pytest.raises(TypeError, match=r"checkpoint\.x: a pathlib"):
        safe_io.save(tmp_path / "bad.pt", {"x": Path(".")})


# ------------------------------------------------------------------------------------- 2. seeding
def test_same_seed_same_results_whether_or_not_the_datasets_were_cached(tmp_path, toy_expert):
    data = tmp_path / "data"
    collecting = run(toy(tmp_path / "a", toy_expert, "dataset.noise_std=0.1", data=data))
    assert (data / "toy").is_dir()
    cached = run(toy(tmp_path / "b", toy_expert, "dataset.noise_std=0.1", data=data))
    assert untimed(collecting) == untimed(cached)
    other_seed = run(toy(tmp_path / "c", toy_expert, "dataset.noise_std=0.1", "seed=1", data=data))
    assert [s["loss_bc"] for s in other_seed["task_stats"]] != [s["loss_bc"] for s in cached["task_stats"]]


def test_collection_draws_from_its_own_seed(tmp_path, toy_expert):
    """A noisy dataset is the same whatever the run's RNG did before, and leaves that RNG alone."""
    from mope.experts.datasets import dataset_for, load_dataset

    def collect(root, burn):
        cfg = compose(["stage=collect", "env=toy", "~logger", f"dataset.root={root}", f"dataset.expert={toy_expert}",
                       "dataset.transitions=60", "dataset.noise_std=0.3", "dataset.only_success=false"])
        torch.manual_seed(burn)
        before = torch.get_rng_state()
        data = load_dataset(dataset_for(cfg))
        assert torch.equal(torch.get_rng_state(), before)
        return data["observation"].clone()

    assert torch.equal(collect(tmp_path / "a", 0), collect(tmp_path / "b", 123))


# ---------------------------------------------------------------------------- 3. silent wrong results
def test_a_nan_row_in_a_dataset_is_refused_naming_the_file(tmp_path):
    from mope.experts.datasets import load_dataset, write_dataset

    n = 30
    data = TensorDict(
        observation=torch.randn(n, 4), action=torch.rand(n, 1), action_loc=torch.randn(n, 1),
        action_scale=torch.rand(n, 1), reward=torch.randn(n, 1), done=torch.zeros(n, 1, dtype=torch.bool),
        success=torch.ones(n, dtype=torch.bool), episode=torch.zeros(n, dtype=torch.int64),
        scenario=torch.zeros(n, dtype=torch.int64), batch_size=[n])
    data["observation"][17, 2] = float("nan")
    write_dataset(data, {}, tmp_path / "ds")
    with pytest.raises(DatasetError, match=r"observation\.memmap holds non-finite values.*1 of 30 rows.*row 17"):
        load_dataset(tmp_path / "ds")


def test_a_nan_loss_stops_training_naming_the_step_and_the_key():
    from mope.cl_baselines import fit_task
    from mope.methods import make_method
    from mope.modules import make_policy
    from mope.replay import make_task_buffer

    n = 64
    data = TensorDict(observation=torch.randn(n, 4), action=torch.rand(n, 1), batch_size=[n])
    data["action"][5] = float("nan")  # one bad label: a batch that draws it has a NaN loss
    policy = make_policy("mlp", 4, 1, hidden_sizes=[8])
    with pytest.raises(TrainingError, match=r"loss_bc is nan at training step \d+"):
        fit_task(policy, make_method("finetune"), make_task_buffer(data, seed=0), steps=50, batch_size=32, lr=1e-2)
    assert all(torch.isfinite(p).all() for p in policy.parameters())  # the NaN step was never applied


@pytest.mark.parametrize("override,key", [
    ("continual.grad_clip=-1", "continual.grad_clip"),
    ("continual.grad_clip=0", "continual.grad_clip"),
    ("continual.log_every=0", "continual.log_every"),
    ("continual.weight_decay=-1", "continual.weight_decay"),
    ("continual.lr=0", "continual.lr"),
    ("continual.eval.num_workers=-1", "continual.eval.num_workers"),
    ("num_threads=0", "num_threads"),
    ("seed=abc", "seed"),
    ("seed=-1", "seed"),
    ("+continual.step_per_task=10", "continual.step_per_task"),
    ("+continual.eval.episode=3", "continual.eval.episode"),
    ("continual.steps_per_task=ten", "continual.steps_per_task"),
    ("+dataset.transition=10", "dataset.transition"),
    ("+expert.lr.beta=1", "expert.lr.beta"),
])
def test_bad_values_fail_at_start_up_before_datasets_or_evaluation(tmp_path, toy_expert, monkeypatch, override, key):
    import mope.continual

    monkeypatch.setattr(mope.continual, "make_datasets", lambda *a, **k: pytest.fail("datasets were loaded"))
    monkeypatch.setattr(mope.continual, "evaluate", lambda *a, **k: pytest.fail("an evaluation ran"))
    with pytest.raises(ConfigError, match=rf"config key `{key}`"):
        run(toy(tmp_path, toy_expert, override))
    assert not (tmp_path / "run" / ".mope.lock").exists()


def test_every_shipped_config_passes_the_schemas():
    """Every experiment, method, policy, env and tasks option composes into a config the schemas accept."""
    from mope.schema import check_sections

    combos = [[]] + [[f"+experiment={p.stem}"] for p in sorted((CONF_DIR / "experiment").glob("*.yaml"))]
    for group in ("method", "policy", "env", "tasks", "logger", "expert", "dataset", "replay"):
        combos += [[f"{group}={p.stem}"] for p in sorted((CONF_DIR / group).glob("*.yaml"))]
    for overrides in combos:
        check_sections(compose(overrides))


def test_toy_continual_runs_with_closed_loop_evaluation(tmp_path, toy_expert):
    res = run(toy(tmp_path, toy_expert, "tasks.order=[intersection,circular]"))
    assert res["complete"] and res["backend"] == "toy"
    R = res["matrices"]["success"]
    assert len(R) == 2 and all(0 <= x <= 1 for row in R for x in row)


# ------------------------------------------------------------------------------ 4. one run per folder
def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _write_lock(folder: Path, pid: int, host: str | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / ".mope.lock"
    path.write_text(json.dumps({"pid": pid, "host": host or socket.gethostname(), "started": "earlier"}))
    return path


def test_a_second_run_on_a_locked_folder_is_refused_naming_the_owner(tmp_path, toy_expert, monkeypatch):
    import mope.continual

    owner = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock = _write_lock(tmp_path / "run", owner.pid)
        monkeypatch.setattr(mope.continual, "make_datasets", lambda *a, **k: pytest.fail("the run started"))
        with pytest.raises(LockError, match=rf"continual\.out_dir {tmp_path / 'run'} is in use by another run "
                                            rf"\(pid {owner.pid} on {socket.gethostname()}"):
            run(toy(tmp_path, toy_expert))
        assert json.loads(lock.read_text())["pid"] == owner.pid  # left alone
    finally:
        owner.kill()
        owner.wait()


def test_a_lock_from_another_host_is_refused_with_how_to_remove_it(tmp_path):
    from mope.lock import FolderLock

    lock = _write_lock(tmp_path, 1, host="elsewhere.example")
    with pytest.raises(LockError, match=rf"pid 1 on elsewhere\.example.*delete {lock}"):
        FolderLock(tmp_path, "expert.out_dir").acquire()


def test_a_stale_lock_is_taken_over_and_released_at_the_end(tmp_path, toy_expert, capsys):
    lock = _write_lock(tmp_path / "run", _dead_pid())
    res = run(toy(tmp_path, toy_expert, "tasks.order=[intersection]"))
    assert res["complete"]
    assert "taking over the stale lock" in capsys.readouterr().out
    assert not lock.exists()  # released on exit


def test_the_lock_is_held_while_the_stage_runs_and_released_on_an_error(tmp_path, monkeypatch):
    import mope.run as mope_run
    from mope.lock import FolderLock

    seen = {}

    def stage(cfg, run_dir):
        lock = Path(cfg.expert.out_dir) / ".mope.lock"
        seen["owner"] = json.loads(lock.read_text())["pid"]
        with pytest.raises(LockError, match="already in use by this process"):
            FolderLock(cfg.expert.out_dir).acquire()
        raise RuntimeError("stage failed")

    monkeypatch.setattr(mope_run, "_resolve", lambda target: stage)
    with pytest.raises(RuntimeError, match="stage failed"):
        run(expert_cfg(tmp_path))
    assert seen["owner"] == os.getpid()
    assert not (tmp_path / "expert" / ".mope.lock").exists()


# ---------------------------------------------------------------------------------- 5. the resume path
class Killed(BaseException):
    """Stands in for a kill -9 at a chosen moment."""


@pytest.mark.parametrize("kill_at", [0, 1, 2])
def test_a_kill_between_checkpoint_and_results_resumes_to_the_unbroken_results(tmp_path, toy_expert, monkeypatch,
                                                                                kill_at):
    """Killed after task_<t>.pt and before results.json (t=0: no results.json at all yet; t=2: the
    last task, whose results.json would say complete); the rerun gives the unbroken run's results."""
    import mope.continual

    unbroken = run(toy(tmp_path / "a", toy_expert, "method=ewc"))
    cfg = toy(tmp_path / "b", toy_expert, "method=ewc")
    real = mope.continual.atomic_write_text
    writes = {"n": 0}

    def write(path, text):
        if Path(path).name == "results.json":
            if writes["n"] == kill_at:
                raise Killed
            writes["n"] += 1
        return real(path, text)

    monkeypatch.setattr(mope.continual, "atomic_write_text", write)
    with pytest.raises(Killed):
        run(cfg)
    out = tmp_path / "b" / "run"
    assert (out / "checkpoints" / f"task_{kill_at}.pt").is_file()
    if kill_at == 0:
        assert not (out / "results.json").exists()
    else:
        on_disk = json.loads((out / "results.json").read_text())
        assert not on_disk["complete"] and len(on_disk["task_stats"]) == kill_at
    monkeypatch.setattr(mope.continual, "atomic_write_text", real)
    resumed = run(cfg)
    assert untimed(resumed) == untimed(unbroken)
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["complete"] and all(x is not None for row in on_disk["matrices"]["success"] for x in row)


@pytest.mark.parametrize("method", [*sorted(method_classes()), "mope policy.gate_structure=cascade"])
def test_every_method_resumes_from_its_tensor_only_checkpoint(tmp_path, toy_expert, method):
    """Each method's state (EWC's Fisher, OWL's bandit and heads, PEN / MoPE's grown columns and the
    cascade gate's frozen decisions) goes through the tensor-only checkpoint and back: a resume from
    task 0 equals the unbroken run. Every conf/method/*.yaml, end to end on the toy env."""
    name, *overrides = method.split()
    cfg = toy(tmp_path, toy_expert, f"method={name}", *overrides)
    unbroken = run(cfg)
    for t in (1, 2):
        (tmp_path / "run" / "checkpoints" / f"task_{t}.pt").unlink()
    resumed = run(cfg)
    assert untimed(resumed) == untimed(unbroken)


def test_a_case_generalization_kill_between_checkpoint_and_results_resumes(tmp_path, toy_expert, monkeypatch):
    import mope.case_generalization as cg

    unbroken = run(toy_case(tmp_path / "a", toy_expert))
    cfg = toy_case(tmp_path / "b", toy_expert)
    real = cg.atomic_write_text
    count = {"n": 0}

    def write(path, text):
        if Path(path).name == "results.json" and "stream" not in Path(path).parts:
            count["n"] += 1
            if count["n"] == 2:  # after iter_1.pt
                raise Killed
        return real(path, text)

    monkeypatch.setattr(cg, "atomic_write_text", write)
    with pytest.raises(Killed):
        run(cfg)
    monkeypatch.setattr(cg, "atomic_write_text", real)
    resumed = run(cfg)
    assert untimed(resumed) == untimed(unbroken)


def test_a_corrupt_checkpoint_or_results_file_is_named_with_what_to_do(tmp_path, toy_expert):
    cfg = toy(tmp_path, toy_expert, "tasks.order=[intersection,circular]")
    run(cfg)
    out = tmp_path / "run"
    (out / "checkpoints" / "task_1.pt").unlink()
    ckpt = out / "checkpoints" / "task_0.pt"
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])  # damaged: half of it
    with pytest.raises(CheckpointError, match=r"task_0\.pt cannot be read.*delete it"):
        run(cfg)
    ckpt.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match=r"task_0\.pt cannot be read.*delete it"):
        run(cfg)
    (out / "results.json").write_text('{"complete": tru')
    with pytest.raises(CheckpointError, match=r"results\.json is not valid JSON .*delete it: rerunning rebuilds it"):
        run(cfg)


# ---------------------------------------------------------------------- 6. one-line errors at start-up
def test_a_wrong_size_expert_fails_collection_on_highway_at_start_up(tmp_path, toy_expert, monkeypatch):
    import mope.envs.factory

    monkeypatch.setattr(mope.envs.factory, "make_isolated_env", lambda *a, **k: pytest.fail("a simulator started"))
    cfg = compose(["stage=collect", "env=highway", "~logger", f"dataset.root={tmp_path}", f"dataset.expert={toy_expert}",
                   f"+run_dir={tmp_path / 'hydra'}"])
    with pytest.raises(ConfigError, match=rf"`dataset\.expert`: {toy_expert} reads 4-dim observations.*env=highway has 259"):
        run(cfg)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "train.py", *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("args,message", [
    (["seed=abc"], "mope: config key `seed`: got 'abc'; it must be an integer >= 0"),
    (["+continual.step_per_task=10"], "mope: config key `continual.step_per_task`: no such key under `continual`"),
    (["stage=collect", "env=toy", "dataset.expert=/nowhere/policy.pt"], "mope: config key `dataset.expert` (/nowhere/policy.pt)"),
])
def test_the_command_line_prints_one_line_and_exits_2(tmp_path, args, message):
    out = _cli(*args, f"hydra.run.dir={tmp_path}")
    assert out.returncode == 2, out.stderr[-2000:]
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert lines == [lines[0]] and lines[0].startswith(message), out.stderr[-2000:]
    assert "Traceback" not in out.stderr


def test_logger_null_on_the_command_line_turns_logging_off():
    out = _cli("logger=null", "--cfg", "job")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "logger: null" in out.stdout
