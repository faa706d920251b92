"""SAC experts on the toy task: learning, the fused update, checkpoint/resume, config errors."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import check_env_specs

from mope.config import ConfigError, compose
from mope.envs.toy import ToyEnvFactory, ToyParams, expected_optimal_return
from mope.envs.yielding import GapAcceptance
from mope.experts import trainer
from mope.experts.checkpoint import load_policy
from mope.experts.sac import FusedSACUpdate, SACUpdater, make_actor, make_loss, make_qvalue
from mope.run import run


def toy_cfg(tmp_path, *overrides):
    return compose(["stage=expert", "env=toy", "~logger", f"expert.out_dir={tmp_path / 'expert'}", f"+run_dir={tmp_path}",
                    "expert.progress_bar=false", "expert.hidden=[64,64]",
                    "expert.frames_per_batch=50", "expert.warmup_frames=500", "expert.log_every_frames=500",
                    *overrides])


def test_toy_env_specs():
    env = ToyEnvFactory({"obs_dim": 6}, seed=3)()
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (6,)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_fused_losses_equal_sacloss(layer_norm):
    cfg = compose(["expert.hidden=[32,32]"]).expert
    spec = Bounded(-1.0, 1.0, shape=(2,))
    torch.manual_seed(0)
    actor = make_actor(5, spec, [32, 32])
    loss, _ = make_loss(actor, make_qvalue(5, 2, [32, 32], layer_norm=layer_norm), spec, cfg)
    with torch.no_grad():
        loss.log_alpha.fill_(-0.7)
        if layer_norm:  # LayerNorm's affine parameters away from (1, 0), different in the two critics
            qnet = loss.qvalue_network.module
            norms = {name for name, m in qnet.named_children() if isinstance(m, torch.nn.LayerNorm)}
            assert norms == {"1", "4"}
            for k, v in loss.qvalue_network_params.items(True, True):
                if k[1] in norms:
                    v.copy_(torch.randn_like(v))
    b = 64
    batch = TensorDict(observation=torch.rand(b, 5), action=torch.rand(b, 2) * 2 - 1,
                       next=TensorDict(observation=torch.rand(b, 5), reward=torch.randn(b, 1),
                                       terminated=torch.rand(b, 1) < 0.2, batch_size=[b]), batch_size=[b])
    batch["next", "done"] = batch["next", "terminated"].clone()
    torch.manual_seed(1)
    ref = loss(batch.clone())
    torch.manual_seed(1)
    fused = FusedSACUpdate(loss, actor).losses(batch["observation"], batch["action"], batch["next", "reward"],
                                               batch["next", "observation"], batch["next", "terminated"])
    for key in ("loss_actor", "loss_qvalue", "loss_alpha", "entropy", "alpha"):
        torch.testing.assert_close(fused[key], ref[key], rtol=1e-5, atol=1e-5)


def test_sac_learns_toy_task(tmp_path):
    """Optimal expected return is ~0.87; a random policy scores about -5 and succeeds ~1/3 of the time."""
    cfg = toy_cfg(tmp_path, "expert.frames=3000", "expert.eval.every_frames=3000", "expert.eval.episodes=30",
                  "expert.checkpoint_every_frames=3000")
    result = run(cfg)
    optimum = expected_optimal_return(ToyParams(**{k: v for k, v in cfg.env.items() if k != "backend"}), n=2001)
    assert result["eval"]["eval/success"] >= 0.9
    assert result["eval"]["eval/return"] >= optimum - 0.35, (result["eval"], optimum)
    # the small policy file rebuilds the same deterministic policy
    actor, info = load_policy(tmp_path / "expert" / "policy.pt")
    assert info["obs_dim"] == 4 and info["frames"] == 3000
    # its only evaluation is also the best one so far
    _, best = load_policy(tmp_path / "expert" / "policy_best.pt")
    assert best["frames"] == 3000 and best["eval"] == result["eval"]
    # and every evaluated actor is kept as a snapshot
    snaps = sorted((tmp_path / "expert" / "snapshots").glob("policy_*.pt"))
    assert [p.name for p in snaps] == ["policy_00003000.pt"]
    assert load_policy(snaps[0])[1]["eval"] == result["eval"]
    state = torch.load(tmp_path / "expert" / "checkpoint" / "state.pt", weights_only=True)
    assert state["counters"]["frames"] == 3000


def test_resume_after_kill_gives_identical_losses(tmp_path, monkeypatch):
    common = ["expert.frames=1500", "expert.checkpoint_every_frames=1000", "expert.eval.episodes=0",
              "expert.hidden=[32,32]", "expert.batch_size=64"]
    recorded: list[float] = []
    original_update = SACUpdater.update

    def recording_update(self, batch):
        out = original_update(self, batch)
        recorded.append(float(out["loss_qvalue"]) + float(out["loss_actor"]))
        return out

    monkeypatch.setattr(SACUpdater, "update", recording_update)
    run(toy_cfg(tmp_path / "a", *common))
    uninterrupted = list(recorded)

    original_publish = trainer.publish_dir

    def publish_then_die(tmp, final):
        original_publish(tmp, final)
        raise KeyboardInterrupt  # the process is killed right after its first checkpoint

    recorded.clear()
    monkeypatch.setattr(trainer, "publish_dir", publish_then_die)
    cfg_b = toy_cfg(tmp_path / "b", *common)
    with pytest.raises(KeyboardInterrupt):
        run(cfg_b)
    state = torch.load(tmp_path / "b" / "expert" / "checkpoint" / "state.pt", weights_only=True)
    done, pending = state["counters"]["updates"], state["counters"]["pending_updates"]
    assert state["counters"]["frames"] == 1000 and pending > 0
    assert recorded == uninterrupted[:done]

    recorded.clear()
    monkeypatch.setattr(trainer, "publish_dir", original_publish)
    result = run(cfg_b)
    assert result["frames"] == 1500
    assert recorded[:pending] == uninterrupted[done:done + pending]

    # a resume with changed learning settings is refused, naming the key to change
    with pytest.raises(ConfigError, match=r"expert\.out_dir.*changed: expert\.gamma"):
        run(toy_cfg(tmp_path / "b", *common, "expert.gamma=0.9"))


@pytest.mark.parametrize("override, key", [
    ("expert.batch_size=0", "expert.batch_size"),
    ("expert.frames=100", "expert.frames"),  # fewer than the 500 warm-up frames
    ("expert.update=magic", "expert.update"),
    ("expert.hidden=[]", "expert.hidden"),
    ("expert.lr.critic=-1", "expert.lr.critic"),
])
def test_bad_expert_config_names_the_key(tmp_path, override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        trainer.check_expert_config(toy_cfg(tmp_path, override).expert)


@pytest.mark.slow
def test_smoke_two_collector_workers(tmp_path):
    """Smoke test (slow: two spawned worker processes): the MultiSyncCollector path trains and evaluates."""
    cfg = toy_cfg(tmp_path, "expert.frames=1000", "expert.num_workers=2", "expert.frames_per_batch=100",
                  "expert.hidden=[32,32]", "expert.eval.every_frames=1000", "expert.checkpoint_every_frames=1000")
    result = run(cfg)
    assert result["frames"] == 1000 and result["eval"]["eval/success"] > 0.5


def test_bc_term_pulls_the_mean_action_to_the_demonstrations_and_resumes_exactly():
    """loss_bc = w ||mean(s) - a_demo||^2 is added to every update; with a large weight the policy's
    mean action goes to the demonstrated one, and the demo sampler's state restores exactly."""
    from torchrl.objectives import SoftUpdate

    from mope.experts.sac import make_optimizer

    cfg = compose(["expert.hidden=[32,32]"]).expert
    spec = Bounded(-1.0, 1.0, shape=(2,))
    torch.manual_seed(0)
    actor = make_actor(5, spec, [32, 32])
    loss, target = make_loss(actor, make_qvalue(5, 2, [32, 32]), spec, cfg)
    upd = SACUpdater(loss, actor, target, make_optimizer(loss, cfg), "fused")
    demo_obs = torch.rand(200, 5)
    demo_act = torch.tensor([0.5, -0.8]).expand(200, 2).clone()
    upd.set_demonstrations(demo_obs, demo_act, weight=50.0, batch_size=64, seed=3)
    b = 64
    batch = TensorDict(observation=torch.rand(b, 5), action=torch.rand(b, 2) * 2 - 1,
                       next=TensorDict(observation=torch.rand(b, 5), reward=torch.zeros(b, 1),
                                       terminated=torch.zeros(b, 1, dtype=torch.bool), batch_size=[b]), batch_size=[b])
    net, prob = actor.module[0].module, actor.module[-1]

    def mean_error():
        with torch.no_grad():
            loc, scale = net(demo_obs)
            mean = prob.distribution_class(loc, scale, **prob.distribution_kwargs).deterministic_sample
        return float((mean - demo_act).abs().mean())

    before = mean_error()
    first = upd.update(batch)["loss_bc"]
    for _ in range(300):
        last = upd.update(batch)["loss_bc"]
    assert float(last) < 0.1 * float(first)
    assert before > 0.4 and mean_error() < 0.2 * before
    state = upd.bc_state()
    a = upd._bc_loss().detach()
    upd.load_bc_state(state)
    assert torch.equal(upd._bc_loss().detach(), a)
    assert isinstance(target, SoftUpdate)


def test_symmetric_demonstration_sampling_and_exact_resume(tmp_path, monkeypatch):
    """``demonstrations.ratio``: that share of every batch comes from the demonstrations (kept in their
    own buffer, never in the online one), with LayerNorm critics; a resume after a kill continues
    with the same losses (the demonstrations are rebuilt and their sampler's state restored)."""
    def fake_demos(cfg, episodes, seed, policy_path=None, successful_only=False, gap_acceptance=False):
        n = 300
        td = TensorDict(observation=torch.full((n, 4), 9.0), action=torch.zeros(n, 1),
                        next=TensorDict(observation=torch.full((n, 4), 9.0), reward=torch.ones(n, 1),
                                        terminated=torch.zeros(n, 1, dtype=torch.bool),
                                        done=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n]), batch_size=[n])
        return td, {"episodes": episodes, "frames": n, "success": 1.0, "kept_episodes": episodes}

    monkeypatch.setattr(trainer, "scripted_demonstrations", fake_demos)
    common = ["expert.frames=1500", "expert.checkpoint_every_frames=1000", "expert.eval.episodes=0",
              "expert.hidden=[32,32]", "expert.batch_size=64", "expert.demonstrations.episodes=3",
              "expert.demonstrations.ratio=0.25", "expert.critic_layer_norm=true"]
    shares, recorded = [], []
    original_update = SACUpdater.update

    def recording_update(self, batch):
        shares.append(int((batch["observation"] == 9.0).all(-1).sum()))
        out = original_update(self, batch)
        recorded.append(float(out["loss_qvalue"]) + float(out["loss_actor"]))
        return out

    monkeypatch.setattr(SACUpdater, "update", recording_update)
    run(toy_cfg(tmp_path / "a", *common))
    assert len(shares) > 500 and set(shares) == {16}  # 0.25 of 64, in every batch
    uninterrupted = list(recorded)
    state = torch.load(tmp_path / "a" / "expert" / "checkpoint" / "state.pt", weights_only=True)
    assert "demo_rng" in state
    assert any("norm" in type(m).__name__.lower() for m in torch.nn.Module.modules(
        make_qvalue(4, 1, [32, 32], layer_norm=True)))

    original_publish = trainer.publish_dir

    def publish_then_die(tmp, final):
        original_publish(tmp, final)
        raise KeyboardInterrupt

    recorded.clear()
    monkeypatch.setattr(trainer, "publish_dir", publish_then_die)
    with pytest.raises(KeyboardInterrupt):
        run(toy_cfg(tmp_path / "b", *common))
    state = torch.load(tmp_path / "b" / "expert" / "checkpoint" / "state.pt", weights_only=True)
    done, pending = state["counters"]["updates"], state["counters"]["pending_updates"]
    assert recorded == uninterrupted[:done] and pending > 0
    recorded.clear()
    monkeypatch.setattr(trainer, "publish_dir", original_publish)
    run(toy_cfg(tmp_path / "b", *common))
    # the updates due at the checkpoint replay exactly (their demonstration rows included); after
    # them the simulator restarts its episode, as in every resume
    assert recorded[:pending] == uninterrupted[done:done + pending]
    with pytest.raises(ConfigError, match=r"expert\.demonstrations\.ratio"):
        trainer.check_expert_config(toy_cfg(tmp_path, "expert.demonstrations.ratio=0.5").expert)
    with pytest.raises(ConfigError, match=r"expert\.demonstrations\.ratio"):
        trainer.check_expert_config(toy_cfg(tmp_path, "expert.demonstrations.episodes=3",
                                            "expert.demonstrations.ratio=1.0").expert)


def test_bc_scale_q_weighs_the_bc_term_by_the_mean_abs_q():
    """``bc_scale=q`` (TD3+BC's normalisation): loss_bc is the fixed term times the batch's mean
    |Q(s, pi(s))|, the very Q of the actor loss; the critics are trained a little first so that
    |Q| is far from 1 and the test can tell the two scales apart."""
    from mope.experts.sac import make_optimizer

    cfg = compose(["expert.hidden=[32,32]", "expert.lr.critic=0.01"]).expert
    spec = Bounded(-1.0, 1.0, shape=(2,))
    torch.manual_seed(0)
    actor = make_actor(5, spec, [32, 32])
    loss, target = make_loss(actor, make_qvalue(5, 2, [32, 32]), spec, cfg)
    upd = SACUpdater(loss, actor, target, make_optimizer(loss, cfg), "fused")
    upd.set_demonstrations(torch.rand(200, 5), torch.rand(200, 2) * 2 - 1, weight=0.4, batch_size=64, seed=3, scale="q")
    b = 64
    batch = TensorDict(observation=torch.rand(b, 5), action=torch.rand(b, 2) * 2 - 1,
                       next=TensorDict(observation=torch.rand(b, 5), reward=torch.full((b, 1), 5.0),
                                       terminated=torch.zeros(b, 1, dtype=torch.bool), batch_size=[b]), batch_size=[b])
    upd.critic_only = True
    for _ in range(100):
        upd.update(batch)
    upd.critic_only = False
    state = upd.bc_state()
    torch.manual_seed(7)
    q = upd.compute(batch)["q_scale"].detach()
    fixed = upd._bc_loss().detach()
    upd.load_bc_state(state)
    torch.manual_seed(7)
    out = upd.update(batch)
    assert float(q) > 3.0  # rewards of 5 per step: |Q| has grown well past 1
    torch.testing.assert_close(out["loss_bc"], fixed * q)
    with pytest.raises(ValueError, match="fused"):
        SACUpdater(loss, actor, target, make_optimizer(loss, cfg), "sacloss").set_demonstrations(
            torch.rand(4, 5), torch.rand(4, 2), 1.0, 4, 0, scale="q")


def test_bc_weight_needs_demonstrations(tmp_path):
    with pytest.raises(ConfigError, match="`expert.demonstrations.bc_weight`"):
        run(toy_cfg(tmp_path, "expert.demonstrations.bc_weight=1.0"))
    with pytest.raises(ConfigError, match="`expert.demonstrations.bc_scale`"):
        run(toy_cfg(tmp_path, "expert.demonstrations.bc_scale=abs"))
    with pytest.raises(ConfigError, match="`expert.demonstrations.bc_scale`"):
        run(toy_cfg(tmp_path, "expert.demonstrations.bc_scale=q", "expert.update=sacloss"))


def test_warm_start_and_critic_pretraining(tmp_path, monkeypatch):
    """``expert.init_policy`` starts from a policy file's actor; during ``critic_pretrain_updates``
    only the critics move (actor weights and alpha stay those of the file), afterwards all do."""
    common = ["expert.hidden=[32,32]", "expert.batch_size=64", "expert.eval.episodes=0",
              "expert.checkpoint_every_frames=1000"]
    run(toy_cfg(tmp_path / "a", *common, "expert.frames=1000"))
    source = tmp_path / "a" / "expert" / "policy.pt"
    start_actor = torch.load(source, weights_only=True)["actor"]

    seen: list[tuple[bool, bool, bool]] = []  # (actor unchanged, alpha unchanged, critics changed) per update
    taus: list[float] = []  # the target critics' Polyak rate of every update
    original_update = SACUpdater.update

    def recording_update(self, batch):
        taus.append(round(1.0 - self.target_updater.eps, 6))
        before = {k: v.clone() for k, v in self.actor.state_dict().items()}
        alpha, q = self.loss.log_alpha.detach().clone(), self.loss.qvalue_network_params.clone()
        out = original_update(self, batch)
        after = self.actor.state_dict()
        seen.append((all(torch.equal(before[k], after[k]) for k in before),
                     torch.equal(alpha, self.loss.log_alpha.detach()),
                     any(not torch.equal(a, b) for a, b in zip(q.values(True, True),
                                                                self.loss.qvalue_network_params.values(True, True)))))
        return out

    monkeypatch.setattr(SACUpdater, "update", recording_update)
    first_weights = {}
    original_make_collector = trainer.make_collector

    def spy_collector(cfg, policy, total_frames, random_frames, seed):
        first_weights.update({k: v.clone() for k, v in policy.state_dict().items()})
        first_weights["random_frames"] = random_frames
        return original_make_collector(cfg, policy, total_frames, random_frames, seed)

    monkeypatch.setattr(trainer, "make_collector", spy_collector)
    run(toy_cfg(tmp_path / "b", *common, "expert.frames=1000", f"expert.init_policy={source}",
                "expert.critic_pretrain_updates=100", "expert.critic_pretrain_tau=0.1"))
    assert taus[:100] == [0.1] * 100 and set(taus[100:]) == {0.005}  # expert.tau after pre-training
    assert first_weights.pop("random_frames") == 0  # warm-up frames come from the warm-started actor
    assert all(torch.equal(first_weights[k], v) for k, v in start_actor.items())
    assert len(seen) > 150
    assert all(a and al and c for a, al, c in seen[:100])
    assert not any(a for a, _, _ in seen[100:]) and not any(al for _, al, _ in seen[100:])

    with pytest.raises(ConfigError, match=r"expert\.init_policy"):
        run(toy_cfg(tmp_path / "c", *common, "expert.init_policy=no/such/policy.pt"))
    with pytest.raises(ConfigError, match=r"`expert\.critic_pretrain_tau`"):
        run(toy_cfg(tmp_path / "c", *common, "expert.critic_pretrain_tau=0"))
    with pytest.raises(ConfigError, match=r"expert\.init_policy.*hidden"):
        run(toy_cfg(tmp_path / "d", "expert.hidden=[16]", "expert.eval.episodes=0", f"expert.init_policy={source}"))


def test_bc_to_the_warm_start_actor_annealed(tmp_path, monkeypatch):
    """``demonstrations.source=init_policy``: the warm start's own actor drives the demonstrations
    (the BC term anchors the actor to where it started); ``bc_decay_updates`` anneals the weight
    linearly to 0 after the critic pre-training."""
    common = ["expert.hidden=[32,32]", "expert.batch_size=64", "expert.eval.episodes=0",
              "expert.checkpoint_every_frames=1000"]
    run(toy_cfg(tmp_path / "a", *common, "expert.frames=1000"))
    source = tmp_path / "a" / "expert" / "policy.pt"
    weights: list[float] = []
    original_update = SACUpdater.update

    def recording_update(self, batch):
        weights.append(self.bc["weight"])
        return original_update(self, batch)

    monkeypatch.setattr(SACUpdater, "update", recording_update)
    demo_calls = []
    original_demos = trainer.scripted_demonstrations

    def spy_demos(cfg, episodes, seed, policy_path=None, successful_only=False, gap_acceptance=False):
        demo_calls.append(policy_path)
        return original_demos(cfg, episodes, seed, policy_path=policy_path, successful_only=successful_only)

    monkeypatch.setattr(trainer, "scripted_demonstrations", spy_demos)
    logged: list[dict] = []
    original_log = trainer.ExpertTraining.log
    monkeypatch.setattr(trainer.ExpertTraining, "log",
                        lambda self, values, step: (logged.append(dict(values)), original_log(self, values, step)))
    run(toy_cfg(tmp_path / "b", *common, "expert.frames=1000", f"expert.init_policy={source}",
                "expert.critic_pretrain_updates=50", "expert.demonstrations.episodes=5",
                "expert.demonstrations.source=init_policy", "expert.demonstrations.bc_weight=2.0",
                "expert.demonstrations.bc_decay_updates=200"))
    assert demo_calls == [str(source)]
    # The drift from the warm start: none while only the critics learn, some once the actor does.
    drifts = [v["train/drift_abs"] for v in logged if "train/drift_abs" in v]
    assert len(drifts) >= 2 and drifts[0] == 0.0 and drifts[-1] > 0.0
    assert "train/drift_0" in logged[-1] and abs(logged[-1]["train/drift_0"]) <= drifts[-1]
    assert weights[:50] == [2.0] * 50  # the critic phase does not count
    assert weights[150] == pytest.approx(2.0 * (1 - 100 / 200))
    assert all(w == 0.0 for w in weights[250:]) and len(weights) > 300
    with pytest.raises(ConfigError, match=r"expert\.demonstrations\.source"):
        run(toy_cfg(tmp_path / "c", *common, "expert.demonstrations.episodes=5", "expert.demonstrations.source=init_policy"))


def test_bc_target_init_policy_labels_the_demonstrations_with_the_warm_start(tmp_path, monkeypatch):
    """``demonstrations.bc_target=init_policy``: another actor drives the demonstrations (they stay
    replay data), and the BC term's labels on those states are the warm start's deterministic
    actions, not the demonstrator's; the default labels them with the demonstrator's actions."""
    from mope.experts.checkpoint import load_policy
    from mope.experts.sac import ActorHead

    common = ["expert.hidden=[32,32]", "expert.batch_size=64", "expert.eval.episodes=0",
              "expert.checkpoint_every_frames=1000"]
    run(toy_cfg(tmp_path / "a", *common, "expert.frames=1000"))
    run(toy_cfg(tmp_path / "d", *common, "expert.frames=1000", "seed=1"))
    warm, demonstrator = tmp_path / "a" / "expert" / "policy.pt", tmp_path / "d" / "expert" / "policy.pt"
    pairs: list[tuple[torch.Tensor, torch.Tensor]] = []
    original = SACUpdater.set_demonstrations

    def spy(self, observation, action, *args, **kwargs):
        pairs.append((observation.clone(), action.clone()))
        return original(self, observation, action, *args, **kwargs)

    monkeypatch.setattr(SACUpdater, "set_demonstrations", spy)

    def actions(path, obs):
        with torch.no_grad():
            return ActorHead(load_policy(str(path))[0]).deterministic_action(obs.float())

    for out, target, label in (("b", "init_policy", warm), ("c", "demonstrator", demonstrator)):
        run(toy_cfg(tmp_path / out, *common, "expert.frames=600", f"expert.init_policy={warm}",
                    "expert.demonstrations.episodes=5", "expert.demonstrations.source=policy",
                    f"expert.demonstrations.policy={demonstrator}", "expert.demonstrations.bc_weight=1.0",
                    f"expert.demonstrations.bc_target={target}"))
        obs, act = pairs[-1]
        assert torch.allclose(act, actions(label, obs), atol=1e-5), target
    # the two actors differ on these states, so the check above tells the labels apart
    assert (actions(warm, obs) - actions(demonstrator, obs)).abs().mean() > 1e-2
    with pytest.raises(ConfigError, match=r"`expert\.demonstrations\.bc_target`"):
        run(toy_cfg(tmp_path / "e", *common, "expert.demonstrations.episodes=5", "expert.demonstrations.bc_weight=1.0",
                    "expert.demonstrations.bc_target=init_policy"))
    with pytest.raises(ConfigError, match=r"`expert\.demonstrations\.bc_target`"):
        run(toy_cfg(tmp_path / "f", *common, "expert.demonstrations.bc_target=self"))


def test_successful_only_keeps_exactly_the_arriving_episodes(tmp_path):
    """``demonstrations.successful_only``: the filtered data are the successful episodes of the same
    drive, whole and in order (a one-step horizon makes about half of the toy's starts unreachable)."""
    from mope.experts.demos import scripted_demonstrations

    common = ["expert.hidden=[32,32]", "expert.batch_size=64", "expert.eval.episodes=0"]
    run(toy_cfg(tmp_path / "a", *common, "expert.frames=1000"))
    demonstrator = str(tmp_path / "a" / "expert" / "policy.pt")
    cfg = toy_cfg(tmp_path / "b", *common, "env.horizon=1")
    every, stats = scripted_demonstrations(cfg, 40, seed=3, policy_path=demonstrator)
    kept, kept_stats = scripted_demonstrations(cfg, 40, seed=3, policy_path=demonstrator, successful_only=True)
    ends = torch.nonzero(every["next", "done"].squeeze(-1)).squeeze(-1).tolist()
    starts = [0] + [e + 1 for e in ends[:-1]]
    arrived = [(a, b) for a, b in zip(starts, ends) if every["next", "reward"][b].item() > 0]  # success adds +1
    assert 0 < len(arrived) < 40, "the drive must mix successes and failures for the test to mean anything"
    assert kept_stats["kept_episodes"] == len(arrived) == round(stats["success"] * 40)
    assert kept_stats["success"] == stats["success"] and stats["kept_episodes"] == 40
    rows = torch.cat([torch.arange(a, b + 1) for a, b in arrived])
    assert kept.shape[0] == kept_stats["frames"] == rows.numel()
    assert torch.equal(kept["observation"], every["observation"][rows])
    assert torch.equal(kept["action"], every["action"][rows])


def test_another_actor_demonstrates_while_the_actor_starts_fresh(tmp_path, monkeypatch):
    """``demonstrations.source=policy``: ``demonstrations.policy`` drives the demonstrations, the
    trained actor is not warm-started from it, and the demonstrator's file is part of the identity."""
    common = ["expert.hidden=[32,32]", "expert.batch_size=64", "expert.eval.episodes=0",
              "expert.checkpoint_every_frames=1000"]
    run(toy_cfg(tmp_path / "a", *common, "expert.frames=1000"))
    demonstrator = str(tmp_path / "a" / "expert" / "policy.pt")
    calls = []
    original_demos = trainer.scripted_demonstrations

    def spy_demos(cfg, episodes, seed, policy_path=None, successful_only=False, gap_acceptance=False):
        calls.append((policy_path, successful_only))
        return original_demos(cfg, episodes, seed, policy_path=policy_path, successful_only=successful_only)

    monkeypatch.setattr(trainer, "scripted_demonstrations", spy_demos)
    demo = ["expert.demonstrations.episodes=10", "expert.demonstrations.source=policy",
            f"expert.demonstrations.policy={demonstrator}", "expert.demonstrations.successful_only=true",
            "expert.demonstrations.ratio=0.5"]
    cfg = toy_cfg(tmp_path / "b", *common, "expert.frames=600", *demo)
    starts = []
    original_init = trainer.ExpertTraining.__init__

    def spy_init(self, *args, **kwargs):
        original_init(self, *args, **kwargs)
        starts.append(torch.cat([p.detach().flatten() for p in self.actor.parameters()]))

    monkeypatch.setattr(trainer.ExpertTraining, "__init__", spy_init)
    run(cfg)
    assert calls == [(demonstrator, True)]
    trained_from = torch.cat([v.detach().flatten() for v in load_policy(demonstrator)[0].parameters()])
    assert starts[0].numel() != trained_from.numel() or not torch.equal(starts[0], trained_from)
    identity = trainer.expert_identity(cfg)["sac"]["demonstrations"]
    assert identity["policy"]["sha256"] and identity["successful_only"] is True
    assert "policy" not in trainer.expert_identity(toy_cfg(tmp_path / "c", *common))["sac"]["demonstrations"]
    with pytest.raises(ConfigError, match=r"expert\.demonstrations\.policy"):
        run(toy_cfg(tmp_path / "d", *common, "expert.demonstrations.episodes=5", "expert.demonstrations.source=policy"))
    with pytest.raises(ConfigError, match=r"expert\.demonstrations\.policy.*source=policy"):
        run(toy_cfg(tmp_path / "e", *common, "expert.demonstrations.episodes=5",
                    f"expert.demonstrations.policy={demonstrator}"))


def test_gap_acceptance_demonstrations_reach_the_scripted_driver(tmp_path, monkeypatch):
    """``demonstrations.source=gap_acceptance``: the scripted driver drives with the yielding rule
    (no actor), and the source is part of the expert's identity."""
    calls = []

    def fake_demos(cfg, episodes, seed, policy_path=None, successful_only=False, gap_acceptance=None):
        calls.append((policy_path, gap_acceptance))
        n = 64
        td = TensorDict(observation=torch.zeros(n, 4), action=torch.zeros(n, 1),
                        next=TensorDict(observation=torch.zeros(n, 4), reward=torch.ones(n, 1),
                                        terminated=torch.zeros(n, 1, dtype=torch.bool),
                                        done=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n]), batch_size=[n])
        return td, {"episodes": episodes, "frames": n, "success": 1.0, "kept_episodes": episodes}

    monkeypatch.setattr(trainer, "scripted_demonstrations", fake_demos)
    common = ["expert.hidden=[32,32]", "expert.batch_size=64", "expert.eval.episodes=0"]
    cfg = toy_cfg(tmp_path / "a", *common, "expert.frames=600", "expert.demonstrations.episodes=3",
                  "expert.demonstrations.source=gap_acceptance", "expert.demonstrations.ratio=0.5")
    run(cfg)
    assert calls == [(None, GapAcceptance())]
    ident = trainer.expert_identity(cfg)["sac"]["demonstrations"]
    assert ident["source"] == "gap_acceptance" and "gap_acceptance" not in ident  # defaults: identity as before the key
    with pytest.raises(ConfigError, match=r"expert\.demonstrations\.source"):
        run(toy_cfg(tmp_path / "b", *common, "expert.demonstrations.episodes=3", "expert.demonstrations.source=yield"))

    # The rule's fields are config keys: they reach the driver and make another expert.
    tuned = toy_cfg(tmp_path / "c", *common, "expert.frames=600", "expert.demonstrations.episodes=3",
                    "expert.demonstrations.source=gap_acceptance", "expert.demonstrations.ratio=0.5",
                    "+expert.demonstrations.gap_acceptance.time_gap=1.5")
    run(tuned)
    assert calls[-1] == (None, GapAcceptance(time_gap=1.5))
    assert trainer.expert_identity(tuned)["sac"]["demonstrations"]["gap_acceptance"] == {"time_gap": 1.5}
    assert trainer.config_hash(trainer.expert_identity(tuned)) != trainer.config_hash(trainer.expert_identity(cfg))
    gap = ["expert.demonstrations.episodes=3", "expert.demonstrations.source=gap_acceptance"]
    for bad, match in (("+expert.demonstrations.gap_acceptance.gap=1", r"gap_acceptance\.gap`.*no field 'gap'"),
                       ("+expert.demonstrations.gap_acceptance.time_gap=-1", r"gap_acceptance`.*time_gap must be > 0"),
                       ("+expert.demonstrations.gap_acceptance.brake=soft", r"gap_acceptance\.brake`.*give a number")):
        with pytest.raises(ConfigError, match=match):
            run(toy_cfg(tmp_path / "d", *common, *gap, bad))
    with pytest.raises(ConfigError, match=r"gap_acceptance`: is only read with .*source=gap_acceptance"):
        run(toy_cfg(tmp_path / "e", *common, "expert.demonstrations.episodes=3",
                    "+expert.demonstrations.gap_acceptance.time_gap=1.5"))


def test_buffer_file_round_trips_items_writer_and_the_buffers_own_generator(tmp_path):
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from mope.experts.buffer_io import load_buffer, save_buffer

    def buffer():
        return TensorDictReplayBuffer(storage=LazyTensorStorage(8), batch_size=3,
                                      generator=torch.Generator().manual_seed(0))

    rb = buffer()
    rb.extend(TensorDict(x=torch.arange(11.0).unsqueeze(-1), batch_size=[11]))  # wraps round: cursor 3
    rb.sample()  # moves the buffer's generator
    save_buffer(rb, tmp_path / "buffer")
    back = buffer()
    load_buffer(back, tmp_path / "buffer")
    assert len(back) == 8 and torch.equal(back.storage.get(torch.arange(8))["x"], rb.storage.get(torch.arange(8))["x"])
    assert back.writer.state_dict() == rb.writer.state_dict()
    assert torch.equal(back.sample()["x"], rb.sample()["x"])  # the same next draw: the generator came back


def _actor_params(policy_file) -> list[torch.Tensor]:
    return list(torch.load(policy_file, weights_only=True)["actor"].values())


def test_actor_ema_is_the_moving_average_of_the_actor_and_resumes_exactly(tmp_path, monkeypatch):
    """``expert.actor_ema``: the average of the actor's weights over its updates (critic-only updates
    excluded), written and evaluated at every evaluation, restored exactly from a checkpoint."""
    decay = 0.95
    common = ["expert.frames=1500", "expert.checkpoint_every_frames=1000", "expert.eval.every_frames=500",
              "expert.eval.episodes=2", "expert.hidden=[32,32]", "expert.batch_size=64",
              "expert.critic_pretrain_updates=50", f"expert.actor_ema={decay}"]
    trajectory: list[list[torch.Tensor]] = []  # the actor's parameters after every update that moved it
    original_update, original_start = SACUpdater.update, trainer.ExpertTraining.start_ema

    def recording_update(self, batch):
        out = original_update(self, batch)
        if not self.critic_only:
            trajectory.append([p.detach().clone() for p in self.actor.parameters()])
        return out

    def recording_start(self):
        if self.ema is None:
            trajectory.append([p.detach().clone() for p in self.actor.parameters()])
        original_start(self)

    monkeypatch.setattr(SACUpdater, "update", recording_update)
    monkeypatch.setattr(trainer.ExpertTraining, "start_ema", recording_start)
    result = run(toy_cfg(tmp_path / "a", *common))
    out = tmp_path / "a" / "expert"

    expected = [p.clone() for p in trajectory[0]]
    for t, params in enumerate(trajectory[1:]):
        d = min(decay, (1 + t) / (10 + t))
        expected = [d * e + (1 - d) * p for e, p in zip(expected, params)]
    assert len(trajectory) - 1 == result["updates"] - 50  # every update but the critic-only ones
    for got, want in zip(_actor_params(out / "policy_ema.pt"), expected, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    assert any(not torch.equal(a, b) for a, b in zip(_actor_params(out / "policy.pt"), expected))  # not the actor
    assert sorted(p.name for p in (out / "snapshots_ema").glob("*.pt")) == [
        "policy_00000500.pt", "policy_00001000.pt", "policy_00001500.pt"]
    # it was evaluated on the held-out episodes, and its file and expert.json say how it did
    _, info = load_policy(out / "policy_ema.pt")
    assert info["eval"]["frames"] == 1500 and "eval/success" in info["eval"]
    assert result["eval_ema"] == info["eval"]

    # killed right after its first checkpoint (1000 frames, before that batch's updates) and resumed: the
    # average comes back from the checkpoint, so after the batch's updates it is the uninterrupted run's
    # (later batches differ: a resumed collector starts new episodes)
    original_publish = trainer.publish_dir

    def publish_then_die(tmp, final):
        original_publish(tmp, final)
        raise KeyboardInterrupt

    monkeypatch.setattr(trainer, "publish_dir", publish_then_die)
    with pytest.raises(KeyboardInterrupt):
        run(toy_cfg(tmp_path / "b", *common))
    monkeypatch.setattr(trainer, "publish_dir", original_publish)
    resumed = run(toy_cfg(tmp_path / "b", *common))
    assert resumed["frames"] == 1500
    snap = "snapshots_ema/policy_00001000.pt"
    for got, want in zip(_actor_params(tmp_path / "b" / "expert" / snap), _actor_params(out / snap), strict=True):
        assert torch.equal(got, want)
    assert load_policy(tmp_path / "b" / "expert" / snap)[1]["eval"] == load_policy(out / snap)[1]["eval"]

    # a run without the average can switch it on when resumed (it is not part of the expert's identity)
    plain = [c for c in common if not c.startswith("expert.actor_ema")]
    run(toy_cfg(tmp_path / "c", *plain[1:], "expert.frames=1000"))
    assert not (tmp_path / "c" / "expert" / "policy_ema.pt").exists()
    run(toy_cfg(tmp_path / "c", *common))
    assert (tmp_path / "c" / "expert" / "snapshots_ema" / "policy_00001500.pt").is_file()
    with pytest.raises(ConfigError, match=r"`expert\.actor_ema`"):
        run(toy_cfg(tmp_path / "d", *plain, "expert.actor_ema=1.0"))
