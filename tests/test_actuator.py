"""Actuator noise (`expert.actuator_noise`): what the env executes, what the trajectory keeps, and the
trainer's wiring (collector only, identity, config errors)."""

from __future__ import annotations

import pytest
import torch

from mope.config import ConfigError, compose
from mope.envs.actuator import ActuatorNoise, ActuatorNoiseFactory
from mope.envs.toy import ToyEnvFactory
from mope.experts import trainer


def recording_env(std, bias_std, seed=0):
    """A toy env through ActuatorNoise whose base env records the action it is stepped with."""
    env = ToyEnvFactory({"obs_dim": 4}, seed=1)()
    spec = env.action_spec
    env.append_transform(ActuatorNoise(std, bias_std, spec.space.low, spec.space.high, seed=seed))
    executed = []
    base_step = env.base_env._step

    def step(td):
        executed.append(td.get("action").clone())
        return base_step(td)

    env.base_env._step = step
    return env, executed


def play(env, commands, executed):
    """Steps ``commands`` (one per step) from a reset; returns (commanded as stored, executed)."""
    executed.clear()
    td = env.reset()
    stored = []
    for a in commands:
        td.set("action", torch.tensor([a]))
        td = env.step(td)
        stored.append(td.get("action").clone())
        td = td.get("next").clone()
        if bool(td.get("done")):
            break
    return torch.stack(stored).reshape(-1), torch.stack(executed).reshape(-1)


def test_bias_is_constant_within_an_episode_redrawn_at_reset_and_the_trajectory_keeps_the_command():
    env, executed = recording_env(std=0.0, bias_std=0.2, seed=5)
    commands = [0.1, -0.2, 0.0, 0.3, -0.1]
    stored, ran = play(env, commands, executed)
    assert torch.equal(stored, torch.tensor(commands[:len(stored)]))  # the command, not the executed action
    offsets = ran - stored
    assert offsets.abs().min() > 1e-4  # perturbed
    assert torch.allclose(offsets, offsets[0].expand_as(offsets), atol=1e-6)  # one bias per episode
    stored2, ran2 = play(env, commands, executed)
    assert not torch.allclose((ran2 - stored2)[0], offsets[0])  # redrawn at the reset

    again, executed_again = recording_env(std=0.0, bias_std=0.2, seed=5)
    s, r = play(again, commands, executed_again)
    assert torch.allclose(r - s, offsets)  # the same seed, the same perturbation


def test_per_step_noise_has_its_std_and_the_executed_action_stays_in_bounds():
    env, executed = recording_env(std=0.3, bias_std=0.0, seed=2)
    offsets = []
    while len(offsets) < 400:
        stored, ran = play(env, [0.0] * 50, executed)
        offsets += (ran - stored).tolist()
    offsets = torch.tensor(offsets)
    assert 0.25 < float(offsets.std()) < 0.35 and abs(float(offsets.mean())) < 0.06
    stored, ran = play(env, [1.0] * 30, executed)
    assert float(ran.max()) <= 1.0 and float(ran.min()) < 1.0  # clipped to the bound, and noisy below it


def test_per_dimension_scales_and_their_errors():
    noise = ActuatorNoise([0.0, 0.5], [0.1, 0.0], torch.tensor([-1.0, -1.0]), torch.tensor([1.0, 1.0]))
    assert torch.equal(noise.std, torch.tensor([0.0, 0.5])) and torch.equal(noise.bias_std, torch.tensor([0.1, 0.0]))
    with pytest.raises(ValueError, match="one per action dimension"):
        ActuatorNoise([0.1, 0.1, 0.1], 0.0, torch.tensor([-1.0, -1.0]), torch.tensor([1.0, 1.0]))
    with pytest.raises(ValueError, match=">= 0"):
        ActuatorNoise(-0.1, 0.0, torch.tensor([-1.0]), torch.tensor([1.0]))


def cfg(tmp_path, *overrides):
    return compose(["stage=expert", "env=toy", "~logger", f"expert.out_dir={tmp_path / 'expert'}", f"+run_dir={tmp_path}",
                    *overrides])


def test_trainer_perturbs_only_the_collectors_env_and_the_identity_names_it(tmp_path):
    off = cfg(tmp_path)
    assert isinstance(trainer.train_env_factory(off, 3), ToyEnvFactory)
    assert "actuator_noise" not in trainer.expert_identity(off)["sac"]  # off: older runs keep their identity

    on = cfg(tmp_path, "expert.actuator_noise.bias_std=0.05", "expert.actuator_noise.std=[0.02]")
    trainer.check_expert_config(on.expert)
    factory = trainer.train_env_factory(on, 3)
    assert isinstance(factory, ActuatorNoiseFactory)
    assert factory.seed == 3 + trainer.ACTUATOR_SEED_OFFSET and factory.bias_std == 0.05 and factory.std == [0.02]
    env = factory()
    assert isinstance(env.transform[-1], ActuatorNoise)
    env.close()
    assert trainer.expert_identity(on)["sac"]["actuator_noise"] == {"std": [0.02], "bias_std": 0.05}
    # the evaluation env stays clean
    assert isinstance(trainer.make_expert_env_factory(on, "eval", 3), ToyEnvFactory)


@pytest.mark.parametrize("override, key", [
    ("expert.actuator_noise.std=-0.1", "expert.actuator_noise.std"),
    ("expert.actuator_noise.bias_std=[0.1,-1]", "expert.actuator_noise.bias_std"),
    ("+expert.actuator_noise.mean=0.1", "expert.actuator_noise"),
])
def test_bad_actuator_noise_names_the_key(tmp_path, override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + "`"):
        trainer.check_expert_config(cfg(tmp_path, override).expert)


def test_sac_trains_through_noisy_actuators(tmp_path):
    """A short run with actuator noise collects, learns and evaluates (on clean actuators)."""
    from mope.run import run

    result = run(cfg(tmp_path, "expert.progress_bar=false", "expert.hidden=[32,32]", "expert.frames=600",
                     "expert.warmup_frames=300", "expert.frames_per_batch=50", "expert.log_every_frames=300",
                     "expert.eval.every_frames=600", "expert.eval.episodes=2", "expert.checkpoint_every_frames=600",
                     "expert.actuator_noise.bias_std=0.1", "expert.actuator_noise.std=0.05"))
    assert result["frames"] == 600 and "eval/success" in result["eval"]
