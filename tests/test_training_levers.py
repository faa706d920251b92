"""The imitation levers of the continual loop: learning-rate schedules, held-out episodes with a
validation loss and best-weights selection, and EWC's Fisher floor."""

import json
import math

import pytest
import torch
from tensordict import TensorDict

from conftest import toy, write_toy_expert
from mope.cl_baselines.ewc import EWC
from mope.cl_baselines.finetune import Finetune
from mope.cl_baselines.train import LR_SCHEDULES, fit_task, lr_at
from mope.errors import ConfigError
from mope.modules import make_policy
from mope.replay.buffers import make_task_buffer
from mope.stream_steps import held_out_losses, split_episodes


@pytest.mark.parametrize("schedule", LR_SCHEDULES)
def test_lr_schedules_start_at_lr_end_at_the_final_ratio_and_never_rise(schedule):
    rates = [lr_at(t, 100, 1e-3, schedule, 0.01) for t in range(0, 121)]
    assert rates[0] == pytest.approx(1e-3)
    end = 1e-3 if schedule == "constant" else 1e-5
    assert rates[100] == pytest.approx(end) and rates[120] == pytest.approx(end)  # extra steps keep the last rate
    assert all(b <= a + 1e-15 for a, b in zip(rates, rates[1:]))
    if schedule == "cosine":
        assert rates[50] == pytest.approx(1e-3 * (0.01 + 0.99 * 0.5))
    if schedule == "step":
        assert rates[49] == pytest.approx(1e-3) and rates[50] == pytest.approx(1e-4) and rates[75] == pytest.approx(1e-5)


def _episodes(n_episodes=10, per=7):
    episode = torch.arange(n_episodes).repeat_interleave(per)
    return TensorDict(observation=torch.randn(len(episode), 3), action=torch.rand(len(episode), 1) * 2 - 1,
                      episode=episode, batch_size=[len(episode)])


def test_split_episodes_holds_out_whole_last_episodes():
    data = _episodes()
    fit, rest = split_episodes(data, 0.2)
    assert set(fit["episode"].tolist()) == set(range(8)) and set(rest["episode"].tolist()) == {8, 9}
    assert len(fit) + len(rest) == len(data)
    whole, none = split_episodes(data, 0.0)
    assert len(whole) == len(data) and len(none) == 0
    shuffled = data[torch.randperm(len(data), generator=torch.Generator().manual_seed(0))]
    fit2, rest2 = split_episodes(shuffled, 0.2)  # not in order: a mask, same episodes held out
    assert set(rest2["episode"].tolist()) == {8, 9} and len(fit2) == len(fit)


def _regression(n=512, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 4, generator=g)
    action = torch.tanh(obs[:, :1] - 0.5 * obs[:, 1:2])
    return TensorDict(observation=obs, action=action, batch_size=[n])


def test_validation_is_logged_and_keep_best_restores_the_lowest_validation_weights():
    torch.manual_seed(0)
    policy = make_policy(name="mlp", obs_dim=4, action_dim=1, hidden_sizes=[16])
    method = Finetune(seed=0, name="finetune")
    train, held = _regression(256, 0), _regression(256, 1)
    logged = []
    stats = fit_task(policy, method, make_task_buffer(train, seed=0), steps=300, batch_size=32, lr=3e-2,
                     log_fn=lambda step, values: logged.append((step, values)),
                     validate=held_out_losses(policy, method, [("held", held)]), validate_every=50, keep_best=True)
    vals = [(s, v["val/loss_bc"]) for s, v in logged if "val/loss_bc" in v]
    assert [s for s, _ in vals] == [50, 100, 150, 200, 250, 300]
    assert vals[-1][1] < vals[0][1]  # it learned
    best_step, best = min(vals, key=lambda sv: sv[1])
    assert stats["best_step"] == best_step and stats["best_val_loss_bc"] == pytest.approx(best)
    # the weights put back are those of the best validation
    assert held_out_losses(policy, method, [("held", held)])()["val/loss_bc"] == pytest.approx(best, rel=1e-5)


def test_ewc_fisher_floor_lifts_zero_fisher_entries_and_is_checked():
    torch.manual_seed(0)
    policy = make_policy(name="mlp", obs_dim=4, action_dim=1, hidden_sizes=[16])
    plain, floored = EWC(seed=0, name="ewc"), EWC(seed=0, name="ewc", fisher_floor=0.1)
    plain.after_task(0, policy, make_task_buffer(_regression(256), seed=0))  # same states for both
    floored.after_task(0, policy, make_task_buffer(_regression(256), seed=0))
    fp, ff = plain.consolidated[0][0], floored.consolidated[0][0]
    mean = sum(float(f.sum()) for f in fp.values()) / sum(f.numel() for f in fp.values())
    assert any(bool((f < 0.1 * mean).any()) for f in fp.values())  # the floor changes something
    for k in fp:
        assert torch.all(ff[k] >= 0.1 * mean - 1e-12)
        assert torch.allclose(ff[k], fp[k].clamp_min(0.1 * mean))
    with pytest.raises(ConfigError, match="method.fisher_floor"):
        EWC(seed=0, name="ewc", fisher_floor=-1)


def test_ewc_floor_keeps_the_old_task_that_the_plain_penalty_lets_go():
    """Two tasks on disjoint input regions: the plain diagonal penalty leaves the units that are off
    on task 0's states free, and task 1 switches them on there; the floor keeps task 0's error low."""
    g = torch.Generator().manual_seed(0)
    obs0 = torch.randn(512, 4, generator=g)
    obs1 = obs0 + 3.0  # another region: units off on task 0's states are on here
    t0 = TensorDict(observation=obs0, action=torch.tanh(obs0[:, :1]), batch_size=[512])
    t1 = TensorDict(observation=obs1, action=-torch.tanh(obs1[:, :1] - 3.0), batch_size=[512])

    def old_task_error(floor):
        torch.manual_seed(0)
        policy = make_policy(name="mlp", obs_dim=4, action_dim=1, hidden_sizes=[64, 64])
        method = EWC(seed=0, name="ewc", ewc_lambda=1e4, fisher_floor=floor)
        fit_task(policy, method, make_task_buffer(t0, seed=0), steps=400, batch_size=64, lr=3e-3)
        method.after_task(0, policy, make_task_buffer(t0, seed=0))
        fit_task(policy, method, make_task_buffer(t1, seed=1), steps=400, batch_size=64, lr=3e-3)
        return held_out_losses(policy, method, [("t0", t0)])()["val/loss_bc"]

    plain, floored = old_task_error(0.0), old_task_error(0.1)
    assert floored < 0.5 * plain, (plain, floored)


@pytest.fixture(scope="module")
def toy_expert(tmp_path_factory):
    return write_toy_expert(tmp_path_factory.mktemp("toy_expert_levers") / "policy.pt")


def test_continual_run_logs_validation_per_scenario_and_holds_episodes_out(tmp_path, toy_expert):
    from mope.run import run

    cfg = toy(tmp_path, toy_expert, "tasks.order=[intersection,circular]", "continual.validation.fraction=0.25",
              "continual.validation.every=10", "continual.validation.tasks=seen", "continual.lr_schedule=cosine",
              "continual.eval.episodes=1", "continual.eval.initial=false")
    run(cfg)
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    first, second = results["task_stats"]
    assert "val/loss_bc/intersection" in first and "val/loss_bc/circular" not in first
    assert {"val/loss_bc/intersection", "val/loss_bc/circular"} <= second.keys()
    assert second["val/loss_bc"] == pytest.approx(
        (second["val/loss_bc/intersection"] + second["val/loss_bc/circular"]) / 2)
    assert all(math.isfinite(s["best_val_loss_bc"]) for s in (first, second))


# ------------------------------------------------------------------------------------------ DAgger
def _untimed(results: dict) -> dict:
    from test_reliability import untimed

    return untimed(results)


def test_dagger_adds_the_learners_states_labelled_by_the_task_expert(tmp_path, toy_expert):
    from mope.dagger import dagger_path, load_rows
    from mope.experts.labelers import Labeler
    from mope.run import run

    cfg = toy(tmp_path, toy_expert, "tasks.order=[intersection]", "continual.dagger.rounds=2",
              "continual.dagger.episodes=2", "continual.dagger.steps=10", "continual.eval.initial=false")
    results = run(cfg)
    stats = results["task_stats"][0]
    rows = load_rows(dagger_path(tmp_path / "run", 0))
    assert stats["dagger_rows"] == len(rows) > 0
    assert stats["steps"] == 30 + 2 * 10  # the task's steps, then 10 after each round
    assert len(stats["dagger_learner_success"]) == 2
    label = Labeler(toy_expert).label(rows["observation"])
    assert torch.allclose(rows["action"], label["action"]) and torch.allclose(rows["action_loc"], label["action_loc"])


def test_dagger_rows_are_part_of_the_task_on_resume(tmp_path, toy_expert):
    """A resume after task 0 reloads task 0's aggregated rows (joint trains on the union of the
    tasks' data, so task 1 sees them): it equals the unbroken run; without the file it would not."""
    from mope.run import run

    cfg = toy(tmp_path, toy_expert, "method=joint", "tasks.order=[intersection,circular]", "continual.dagger.rounds=1",
              "continual.dagger.episodes=2", "continual.dagger.steps=10")
    unbroken = run(cfg)
    out = tmp_path / "run"
    (out / "checkpoints" / "task_1.pt").unlink()
    (out / "dagger" / "task_1.pt").unlink()
    assert _untimed(run(cfg)) == _untimed(unbroken)
    (out / "checkpoints" / "task_1.pt").unlink()
    (out / "dagger" / "task_0.pt").unlink()  # the control: without task 0's rows the reservoir differs
    assert _untimed(run(cfg)) != _untimed(unbroken)


def test_ema_puts_the_moving_average_of_the_iterates_into_the_policy():
    train = _regression(256, 0)

    def run(ema_decay):
        torch.manual_seed(0)
        policy = make_policy(name="mlp", obs_dim=4, action_dim=1, hidden_sizes=[16])
        iterates = [[p.detach().clone() for p in policy.parameters()]]
        fit_task(policy, Finetune(seed=0, name="finetune"), make_task_buffer(train, seed=0), steps=60,
                 batch_size=32, lr=3e-2, log_every=1, ema_decay=ema_decay,
                 log_fn=lambda step, values: iterates.append([p.detach().clone() for p in policy.parameters()]))
        return policy, iterates

    averaged, _ = run(0.9)
    last, iterates = run(None)  # the same batches, so the same iterates
    ema = [p.clone() for p in iterates[0]]
    for t, params in enumerate(iterates[1:]):
        decay = min(0.9, (1 + t) / (10 + t))
        ema = [decay * e + (1 - decay) * p for e, p in zip(ema, params)]
    for got, want, final in zip(averaged.parameters(), ema, last.parameters()):
        assert torch.allclose(got, want, atol=1e-6)
    assert not all(torch.allclose(a, b) for a, b in zip(averaged.parameters(), last.parameters()))


def test_ema_is_checked_and_left_out_of_old_run_identities():
    from mope.config import compose
    from mope.continual import check_continual_config
    from mope.results import learner_identity

    cfg = compose(["env=toy"])
    assert "ema_decay" not in learner_identity(cfg)["continual"]  # folders written before the key still resume
    on = compose(["env=toy", "continual.ema_decay=0.999"])
    assert learner_identity(on)["continual"]["ema_decay"] == 0.999
    for bad in ("continual.ema_decay=1.0", "continual.ema_decay=0"):
        with pytest.raises(ConfigError, match="continual.ema_decay"):
            check_continual_config(compose(["env=toy", bad]))
    both = compose(["env=toy", "continual.ema_decay=0.99", "continual.validation.fraction=0.1",
                    "continual.validation.keep_best=true"])
    with pytest.raises(ConfigError, match="keep_best"):
        check_continual_config(both)
