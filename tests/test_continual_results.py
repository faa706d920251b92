"""The stream core (mope.results) on real records: toy-env runs of both stream loops write
``results.json`` and checkpoints that :class:`Results` reads back to the same bytes, the identity check
refuses another config, and a rerun resumes after the last consecutive checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import toy, toy_case, write_toy_expert
from mope.errors import CheckpointError, ConfigError
from mope.results import (CHECKPOINTS_DIR, FORMAT, RESULTS_FILE, Checkpoints, Results, check_same_run, load_checkpoint,
                          read_results)
from mope.run import run


@pytest.fixture(scope="module")
def toy_expert(tmp_path_factory):
    return write_toy_expert(tmp_path_factory.mktemp("toy_expert") / "policy.pt")


def two_tasks(root: Path, expert: Path, *overrides: str):
    """A tiny two-task continual run on the toy env."""
    return toy(root, expert, "tasks.order=[intersection,circular]", "continual.steps_per_task=20",
               "continual.eval.episodes=2", *overrides)


@pytest.fixture(scope="module")
def continual_run(tmp_path_factory, toy_expert):
    """A finished toy continual run: its config, folder and returned record."""
    root = tmp_path_factory.mktemp("continual")
    cfg = two_tasks(root, toy_expert)
    return cfg, root / "run", run(cfg)


def test_a_continual_record_round_trips_to_the_same_bytes(continual_run):
    _, out, returned = continual_run
    text = (out / RESULTS_FILE).read_text()
    record = Results.read(out / RESULTS_FILE)
    assert record.format == FORMAT and record.complete and record.tasks == ["intersection", "circular"]
    assert record.iterations is None and record.stream is None and record.extra == {}
    assert record.to_json() == text
    assert list(record.to_dict()) == list(json.loads(text))  # the keys in the order they were written
    assert json.loads(Results.from_dict(returned).to_json()) == json.loads(text)
    # Each checkpoint holds the record of its task: the first one is not complete yet.
    first = Results.from_json(load_checkpoint(out / CHECKPOINTS_DIR / "task_0.pt")["results"])
    assert not first.complete and len(first.task_stats) == 1
    assert first.matrices["success"][1] == [None, None]


def test_every_task_row_records_what_its_training_and_evaluation_cost(continual_run):
    """The cost keys the report's sweep plan reads: CPU and wall seconds of each task's training and
    evaluation, and the episodes and env steps each evaluation played (the initial one in task 0's row)."""
    _, out, returned = continual_run
    rows = returned["task_stats"]
    for t, row in enumerate(rows):
        for key in ("train_cpu_seconds", "train_wall_seconds", "eval_cpu_seconds", "eval_wall_seconds"):
            assert row[key] > 0, (t, key)
        played = json.loads((out / f"episodes_task_{t}.json").read_text())
        assert row["eval_episodes"] == sum(len(v) for v in played.values()) == 2 * 2
        assert row["eval_env_steps"] == sum(e["length"] for v in played.values() for e in v) > 0
    assert rows[0]["initial_eval_episodes"] == 2 * 2 and rows[0]["initial_eval_cpu_seconds"] > 0
    assert not any(k.startswith("initial_eval") for k in rows[1])


def test_a_case_generalization_record_round_trips_with_its_iterations(tmp_path, toy_expert):
    cfg = toy_case(tmp_path, toy_expert, "method=er", "case_generalization.iterations=1",
                   "continual.eval.episodes=2", "case_generalization.eval_episodes=2",
                   "case_generalization.probe_episodes=3")
    returned = run(cfg)
    path = tmp_path / "run" / RESULTS_FILE
    record = Results.read(path)
    assert record.to_json() == path.read_text()
    assert [it["iteration"] for it in record.iterations] == [0, 1] and record.stream["tasks"] == ["intersection"]
    assert record.final_eval_episodes is None and "final_eval_episodes" not in record.to_dict()
    assert record.to_dict() == returned
    # Each iteration row carries its cost: the evaluation's, and from iteration 1 the improvement's.
    for it in record.iterations:
        played = json.loads((tmp_path / "run" / f"episodes_iter_{it['iteration']}.json").read_text())
        assert it["eval_cpu_seconds"] > 0 and it["eval_episodes"] == len(played) == 2
        assert it["eval_env_steps"] == sum(e["length"] for e in played) > 0
        assert ("improve_cpu_seconds" in it) == (it["iteration"] > 0)


def test_unknown_keys_are_kept_and_written_after_the_fields(continual_run):
    _, out, _ = continual_run
    data = {**json.loads((out / RESULTS_FILE).read_text()), "note": "added by hand"}
    record = Results.from_dict(data)
    assert record.extra == {"note": "added by hand"} and list(record.to_dict())[-1] == "note"
    assert record.to_dict() == data


@pytest.mark.parametrize("text,match", [
    ('{"complete": tru', r"is not valid JSON .*delete it: rerunning rebuilds it"),
    ("[1, 2]", r"does not hold a results record; delete it"),
    ('{"complete": true}', r"is not a complete results record \(missing method, label.*\); delete it"),
])
def test_a_corrupt_results_file_is_named_with_what_to_do(tmp_path, text, match):
    path = tmp_path / RESULTS_FILE
    path.write_text(text)
    with pytest.raises(CheckpointError, match=match):
        Results.read(path)
    assert Results.read(tmp_path / "nowhere.json") is None and read_results(tmp_path / "nowhere.json") is None


def test_the_identity_check_refuses_a_changed_config(continual_run, toy_expert):
    from mope.continual import continual_identity

    cfg, out, returned = continual_run
    check_same_run(out, continual_identity(cfg))  # the same config passes
    changed = continual_identity(two_tasks(out.parent, toy_expert, "continual.lr=0.5"))
    with pytest.raises(ConfigError, match=r"results\.json was written by a run with a different config "
                                          r"\(differs in: continual\)"):
        check_same_run(out, changed)
    with pytest.raises(ConfigError, match=r"task_1\.pt was written by a run with a different config"):
        load_checkpoint(out / CHECKPOINTS_DIR / "task_1.pt", changed)
    assert returned["identity"] == json.loads(json.dumps(continual_identity(cfg)))
    # and the loop itself refuses to resume into the folder
    with pytest.raises(ConfigError, match="different config"):
        run(two_tasks(out.parent, toy_expert, "continual.lr=0.5"))


def test_another_expert_is_another_run_and_the_record_names_its_expert(continual_run, toy_expert, tmp_path):
    """The identity holds each task's dataset key, so a folder is not resumed on another expert's
    data; results.json records per task the expert's sha256 (and no quote: the toy expert has no
    eval.json)."""
    import shutil

    import torch

    from mope.continual import continual_identity
    from mope.experts.checkpoint import file_sha256

    cfg, out, returned = continual_run
    assert set(returned["experts"]) == {"intersection", "circular"}
    rec = returned["experts"]["circular"]
    assert rec["expert_sha256"] == file_sha256(toy_expert) and rec["success"] is None
    assert rec["key"] == returned["identity"]["datasets"]["circular"]
    other = tmp_path / "other" / "policy.pt"
    other.parent.mkdir()
    shutil.copyfile(toy_expert, other)
    state = torch.load(other, weights_only=True)
    state["frames"] = 1  # the same actor, another file: another expert as far as the data is concerned
    torch.save(state, other)
    changed = continual_identity(two_tasks(out.parent, other))
    with pytest.raises(ConfigError, match=r"differs in: datasets"):
        check_same_run(out, changed)


def test_a_rerun_resumes_after_the_last_consecutive_checkpoint(tmp_path, toy_expert, capsys):
    cfg = two_tasks(tmp_path, toy_expert, "tasks.order=[intersection,circular,roundabout]")
    unbroken = run(cfg)
    ckpts = Checkpoints(tmp_path / "run" / CHECKPOINTS_DIR, "task")
    assert ckpts.last_finished(3) == 2
    ckpts.path(1).unlink()  # task_2.pt is still there, but after a gap
    assert ckpts.last_finished(3) == 0 and ckpts.last_finished(0) == -1
    capsys.readouterr()
    resumed = run(cfg)
    assert "at task 1 (circular)" in capsys.readouterr().out
    assert resumed["matrices"] == unbroken["matrices"]
    assert [s["loss_bc"] for s in resumed["task_stats"]] == [s["loss_bc"] for s in unbroken["task_stats"]]


def _tensors(tree) -> list:
    """Every tensor of a nested checkpoint entry, in a fixed order."""
    import torch

    if isinstance(tree, torch.Tensor):
        return [tree]
    if isinstance(tree, dict):
        return [x for k in sorted(tree, key=str) for x in _tensors(tree[k])]
    if isinstance(tree, (list, tuple)):
        return [x for v in tree for x in _tensors(v)]
    return []


def test_trained_from_evaluates_another_runs_weights_without_training(tmp_path, toy_expert, monkeypatch):
    """``continual.trained_from``: every task's weights are the source run's checkpoint, not trained again;
    with nothing test-time changed the rows repeat the source's; a test-time key may differ (a new
    identity); a training key may not, and the error names it."""
    import torch

    import mope.continual as continual

    src = tmp_path / "src"
    run(two_tasks(src, toy_expert, "method=mope"))
    source = json.loads((src / "run" / RESULTS_FILE).read_text())

    def no_training(*args, **kwargs):
        raise AssertionError("a run with continual.trained_from trained")

    monkeypatch.setattr(continual, "learn_task", no_training)
    same = run(two_tasks(tmp_path / "same", toy_expert, "method=mope", f"continual.trained_from={src / 'run'}"))
    for t in range(2):
        a, b = (load_checkpoint(root / "run" / CHECKPOINTS_DIR / f"task_{t}.pt")["policy"]
                for root in (src, tmp_path / "same"))
        assert len(_tensors(a)) == len(_tensors(b)) > 0
        assert all(torch.equal(x, y) for x, y in zip(_tensors(a), _tensors(b)))
    assert same["matrices"] == source["matrices"] and same["gates"] == source["gates"]
    for mine, theirs in zip(same["task_stats"], source["task_stats"]):
        assert mine["trained_from"] == str(src / "run")
        assert mine["train_cpu_seconds"] == theirs["train_cpu_seconds"] and mine["steps"] == theirs["steps"]
        assert mine["eval_cpu_seconds"] != theirs["eval_cpu_seconds"]  # its own evaluation, measured again
    assert same["identity"]["continual"]["trained_from"] == str(src / "run")
    assert "trained_from" not in source["identity"]["continual"]  # left out at null: old folders resume

    routed = run(two_tasks(tmp_path / "routed", toy_expert, "method=mope", "policy.route_threshold=0.5",
                           f"continual.trained_from={src / 'run'}"))
    assert routed["identity"]["policy"]["route_threshold"] == 0.5 and routed["complete"]

    with pytest.raises(ConfigError, match=r"continual\.trained_from.*differs in: continual\.steps_per_task"):
        run(two_tasks(tmp_path / "bad", toy_expert, "method=mope", "continual.steps_per_task=21",
                      f"continual.trained_from={src / 'run'}"))
    with pytest.raises(ConfigError, match=r"continual\.trained_from.*has no results\.json"):
        run(two_tasks(tmp_path / "none", toy_expert, "method=mope", f"continual.trained_from={tmp_path / 'nowhere'}"))


def test_owls_oracle_row_evaluates_the_bandit_runs_weights(tmp_path, toy_expert):
    """The use it was made for: OWL's oracle-head row from the bandit run's checkpoints."""
    src = tmp_path / "owl"
    run(two_tasks(src, toy_expert, "method=owl"))
    oracle = run(two_tasks(tmp_path / "oracle", toy_expert, "method=owl", "method.head_selection=oracle",
                           "label=owl_oracle", f"continual.trained_from={src / 'run'}"))
    assert oracle["complete"] and oracle["label"] == "owl_oracle"
    assert oracle["identity"]["method"]["head_selection"] == "oracle"
    assert all(row["trained_from"] == str(src / "run") for row in oracle["task_stats"])


def test_owl_records_the_head_that_drove_each_episode_and_the_report_tables_it(tmp_path, toy_expert):
    """Each final episode's record names its head: the oracle row always the scenario's own, the bandit
    row one of the heads it has; the report's OWL table reads them (own-head share 1 for the oracle)."""
    import csv

    from mope.report import make_report

    src = tmp_path / "runs" / "owl"
    run(two_tasks(src, toy_expert, "method=owl", "continual.eval.episodes=4"))
    run(two_tasks(tmp_path / "runs" / "oracle", toy_expert, "method=owl", "method.head_selection=oracle",
                  "continual.eval.episodes=4", "label=owl_oracle", f"continual.trained_from={src / 'run'}"))
    tasks = ["intersection", "circular"]
    for name in ("owl", "oracle"):
        final = json.loads((tmp_path / "runs" / name / "run" / "episodes_task_1.json").read_text())
        for scenario in tasks:
            heads = [e["head"] for e in final[scenario]]
            assert len(heads) == 4 and set(heads) <= {0, 1}, (name, scenario, heads)
            if name == "oracle":
                assert heads == [tasks.index(scenario)] * 4
    report = make_report(tmp_path / "runs", tmp_path / "report")
    rows = list(csv.DictReader((tmp_path / "report" / "owl_heads.csv").open()))
    oracle = {r["scenario"]: r for r in rows if r["method"] == "owl_oracle"}
    assert set(oracle) == set(tasks) and all(float(r["own_head_share"]) == 1.0 for r in oracle.values())
    assert all(float(r["own_head_last_quarter"]) == 1.0 for r in oracle.values())
    final = json.loads((tmp_path / "runs" / "oracle" / "run" / "episodes_task_1.json").read_text())
    for scenario in tasks:  # 4 episodes: the last quarter is the last one
        assert float(oracle[scenario]["success_last_quarter"]) == float(final[scenario][-1]["success"])
    bandit = [r for r in rows if r["method"] == "owl"]
    assert len(bandit) == 2 and all(0.0 <= float(r["own_head_share"]) <= 1.0 for r in bandit)
    assert "OWL: which head drove the final episodes" in (report.out / "report.md").read_text()


def test_joint_scale_steps_trains_each_task_in_proportion_to_the_union(tmp_path, toy_expert):
    """``method.scale_steps``: joint's task i trains (i + 1) × steps_per_task steps; off, every task the same."""
    from mope.results import learner_identity

    cfg = two_tasks(tmp_path / "scaled", toy_expert, "method=joint", "method.from_scratch=true", "method.scale_steps=true")
    scaled = run(cfg)
    assert [row["steps"] for row in scaled["task_stats"]] == [20, 40]
    assert learner_identity(cfg)["method"]["scale_steps"] is True
    cfg = two_tasks(tmp_path / "fixed", toy_expert, "method=joint", "method.scale_steps=false")
    fixed = run(cfg)
    assert [row["steps"] for row in fixed["task_stats"]] == [20, 20]
    # Off, the key is left out of the identity, so joint folders written before it existed still resume.
    assert "scale_steps" not in learner_identity(cfg)["method"]
