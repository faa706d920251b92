"""Case generalization (stage=case_generalization): failure probes on train seeds, labelling, the
iteration loop end to end on MetaDrive and highway-env (tiny budgets, random experts), its results and resume."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mope.case_generalization import (check_config, is_failure, labeler_paths, load_aggregated, make_labeler,
                                      probe_seeds, run_case_generalization, scripted_rule)
from mope.config import ConfigError, compose, to_container
from mope.results import check_identity
from mope.envs.yielding import GapAcceptance
from mope.envs.scenarios import scenario_from_config
from mope.errors import CheckpointError
from mope.eval import EpisodeResult, EpisodeRunner, eval_jobs
from mope.experts.labelers import (LABELER_STATE, POLICY_STATE, Labeler, RoutedLabeler, ScriptedAction,
                                   ScriptedLabeler, aggregate, segment_code)


def _random_policy(path, seed):
    from torchrl.data import Bounded

    from mope.experts.checkpoint import save_policy
    from mope.experts.sac import make_actor

    spec = Bounded(-1.0, 1.0, shape=(2,))
    torch.manual_seed(seed)
    save_policy(path, make_actor(259, spec, [32]), obs_dim=259, action_low=spec.space.low,
                action_high=spec.space.high, hidden=[32], activation="relu", config={}, frames=0)
    return path


@pytest.fixture(scope="session")
def urban_labeler(tmp_path_factory):
    """An untrained SAC actor saved as the urban labeler's policy.pt (the loop only needs its labels)."""
    return _random_policy(tmp_path_factory.mktemp("labeler") / "urban" / "policy.pt", 7)


@pytest.fixture(scope="session")
def kind_experts(tmp_path_factory):
    """Three different untrained SAC actors, one per scenario kind: ``{kind: policy.pt}``."""
    root = tmp_path_factory.mktemp("kind_experts")
    return {k: _random_policy(root / k / "policy.pt", 11 + i)
            for i, k in enumerate(("intersection", "circular", "roundabout"))}


def tiny(tmp_path, experts, labeler, *overrides):
    return compose([
        "+experiment=case_generalization", "~logger", f"continual.out_dir={tmp_path / 'run'}",
        f"dataset.root={tmp_path / 'data'}", f"dataset.expert={experts}/${{scenario}}/policy.pt",
        "dataset.transitions=150", "dataset.only_success=false", "tasks.order=[intersection]",
        "continual.steps_per_task=20", "continual.batch_size=32", "continual.eval.episodes=1",
        "continual.eval.num_workers=0", "continual.eval.initial=false", "continual.progress=false",
        "continual.log_every=10", "policy.hidden_sizes=[32,32]", "replay.history_size=100",
        f"case_generalization.labeler={labeler}", "case_generalization.iterations=2",
        "case_generalization.eval_episodes=2", "case_generalization.probe_episodes=2",
        "case_generalization.num_workers=0", "case_generalization.renders=0", "scenarios.urban.horizon=60",
        *overrides])


# ------------------------------------------------------------------------------------ fast tests
def test_labels_are_the_labelers_mean_action_and_rows_are_the_visited_states(urban_labeler):
    from mope.experts.checkpoint import load_policy
    from mope.experts.datasets import ExpertPolicy

    labeler = Labeler(urban_labeler)
    rng = np.random.default_rng(0)
    fail = EpisodeResult("urban", 3, False, True, False, False, -5.0, 6, 0.1,
                         observations=rng.random((6, 259), dtype=np.float32))
    drive = EpisodeResult("urban", 3, True, False, False, False, 9.0, 4, 1.0,
                          observations=rng.random((4, 259), dtype=np.float32))
    w = aggregate([fail], [drive], labeler)
    assert len(w) == 10
    assert torch.equal(w["observation"][w["source"] == POLICY_STATE], torch.as_tensor(fail.observations))
    assert torch.equal(w["observation"][w["source"] == LABELER_STATE], torch.as_tensor(drive.observations))
    assert torch.equal(w["seed"], torch.full((10,), 3))
    # Exactly the labeler's deterministic action and its pre-tanh Gaussian on those states. Each
    # episode is labelled as one batch, and the expected values are computed on the same batches:
    # a matmul's last bits may depend on the batch size on some CPUs.
    net = ExpertPolicy(load_policy(urban_labeler)[0], 0.0)
    for source, episode in ((POLICY_STATE, fail), (LABELER_STATE, drive)):
        rows = w["source"] == source
        with torch.no_grad():
            _, mean, loc, scale = net(torch.as_tensor(episode.observations))
        assert torch.equal(w["action"][rows], mean) and torch.equal(w["action_loc"][rows], loc)
        assert torch.equal(w["action_scale"][rows], scale)
    assert torch.all(w["action"].abs() <= 1)
    # A window keeps the last states of a failure episode only.
    w3 = aggregate([fail], [drive], labeler, window=3)
    assert torch.equal(w3["observation"][w3["source"] == POLICY_STATE], torch.as_tensor(fail.observations[-3:]))
    assert len(aggregate([], [], labeler)) == 0


def test_routed_labeler_labels_every_row_with_the_expert_of_its_segment(kind_experts):
    from mope.experts.checkpoint import load_policy
    from mope.experts.datasets import ExpertPolicy

    labeler = RoutedLabeler(kind_experts)
    obs = torch.as_tensor(np.random.default_rng(1).random((7, 259), dtype=np.float32))
    segs = ["circular", "intersection", "circular", "roundabout", "roundabout", "intersection", "circular"]
    w = labeler.label(obs, segs)
    assert torch.equal(w["observation"], obs)
    with torch.no_grad():
        for kind, path in kind_experts.items():
            rows = [i for i, s in enumerate(segs) if s == kind]
            _, mean, loc, scale = ExpertPolicy(load_policy(path)[0], 0.0)(obs[rows])
            assert torch.equal(w["action"][rows], mean)
            assert torch.equal(w["action_loc"][rows], loc) and torch.equal(w["action_scale"][rows], scale)
    # The experts differ, so routing matters: labelling everything as `circular` changes some rows.
    assert not torch.equal(labeler.label(obs, ["circular"] * 7)["action"], w["action"])
    # Failure episodes carry their segments into aggregate().
    fail = EpisodeResult("urban", 4, False, True, False, False, -5.0, 7, 0.1, observations=obs.numpy(), segments=segs)
    assert torch.equal(aggregate([fail], [], labeler)["action"], w["action"])
    with pytest.raises(ConfigError, match="no expert for segment 'merge'"):
        labeler.label(obs[:1], ["merge"])
    with pytest.raises(ValueError, match="one segment per observation"):
        labeler.label(obs, None)


def test_labeler_config_shipped_path_or_mapping(kind_experts, urban_labeler):
    from mope.experts.datasets import shipped_expert

    for backend in ("metadrive", "highway"):
        paths = labeler_paths(compose(["+experiment=case_generalization", f"env={backend}"]))
        assert paths == {k: str(shipped_expert(backend, k)) for k in ("intersection", "circular", "roundabout")}
    single = compose(["+experiment=case_generalization", f"case_generalization.labeler={urban_labeler}"])
    assert isinstance(make_labeler(single), Labeler)
    def as_override(paths):
        return "case_generalization.labeler={" + ",".join(f"{k}:'{v}'" for k, v in paths.items()) + "}"

    mapping = compose(["+experiment=case_generalization", as_override(kind_experts)])
    routed = make_labeler(mapping)
    assert isinstance(routed, RoutedLabeler) and routed.paths == {k: str(v) for k, v in kind_experts.items()}
    missing = compose(["+experiment=case_generalization",
                       as_override({**kind_experts, "roundabout": "/nowhere/policy.pt"})])
    with pytest.raises(ConfigError, match="`case_generalization.labeler.roundabout`"):
        check_config(missing)


def test_routed_labeler_drives_each_urban_layout_with_its_expert_on_highway(kind_experts):
    """highway-env's urban seed is one layout: the runner reports it as every step's segment, and the
    routed labeler's actions are exactly that layout's expert's."""
    from mope.experts.labelers import ExpertActor
    from mope.experts.checkpoint import load_policy

    cfg = compose(["+experiment=case_generalization", "env=highway"])
    spec = scenario_from_config(cfg, "urban")
    labeler = RoutedLabeler(kind_experts)
    seeds = [spec.eval_seeds.start + i for i in range(6)]
    with EpisodeRunner("highway", {}, num_workers=0) as runner:
        routed = runner.run(labeler, [(spec, s) for s in seeds], record_observations=True, max_steps=8, progress=False)
        layouts = [r.segments[0] for r in routed]
        assert all(len(set(r.segments)) == 1 and len(r.segments) == r.length for r in routed)
        assert len(set(layouts)) >= 2, layouts  # 6 seeds draw more than one layout
        for r, kind in zip(routed, layouts):
            alone = runner.run(ExpertActor(load_policy(kind_experts[kind])[0]), [(spec, r.scenario_seed)],
                               record_observations=True, max_steps=8, progress=False)[0]
            np.testing.assert_array_equal(alone.observations, r.observations)
            assert alone.return_ == r.return_


def test_metadrive_urban_segment_follows_the_route_blocks(md_env):
    """MetaDrive's urban route is three blocks: the segment is the kind of the block the ego drives
    on or towards, so it starts at the first block's kind and only moves forward along the route."""
    cfg = compose(["+experiment=case_generalization"])
    spec = scenario_from_config(cfg, "urban")
    env = md_env(spec, split="eval")
    kinds = {"X": "intersection", "C": "circular", "O": "roundabout"}
    for seed in (spec.eval_seeds.start, spec.eval_seeds.start + 1):
        obs, info = env.reset(options={"scenario_seed": seed})
        cps = env.metadrive.agent.navigation.checkpoints
        blocks = [kinds[c[1]] for c in cps if len(c) > 1 and c[1] in kinds]  # one entry per route node
        segs = [info["segment"]]
        for _ in range(150):
            obs, _, term, trunc, info = env.step(env.scripted_action())
            segs.append(info["segment"])
            if term or trunc:
                break
        runs = [k for i, k in enumerate(segs) if i == 0 or segs[i - 1] != k]
        route = [k for i, k in enumerate(blocks) if i == 0 or blocks[i - 1] != k]
        assert runs == route[: len(runs)], (runs, cps)  # starts at the first block, never goes back


def test_metadrive_segment_handover_hands_a_curve_to_the_next_block_that_many_metres_early(md_env):
    """``metadrive.segment_handover: {circular: 40}`` on a fixed X-C-O urban route: the segment turns
    to ``roundabout`` while the ego is still on the curve block, within 40 m of its end, and earlier
    than without the option; the intersection's handover is untouched."""
    from mope.envs.scenarios import load_scenario

    def switches(handover):
        spec = load_scenario("urban", {"traffic_density": 0.0, "metadrive": {
            "map": "XCO", "curve_radius": [20.0, 25.0], "curve_angle": [90.0, 135.0], "segment_handover": handover}})
        env = md_env(spec, split="eval")
        obs, info = env.reset(options={"scenario_seed": spec.eval_seeds.start})
        nav, first = env.metadrive.agent.navigation, {}
        for step in range(600):
            obs, _, term, trunc, info = env.step(env.scripted_action())
            if info["segment"] not in first:
                road = nav.current_road
                left = nav.current_lane.length - nav.current_lane.local_coordinates(env.metadrive.agent.position)[0]
                first[info["segment"]] = (step, road.end_node, float(left))
            if term or trunc or "roundabout" in first:
                break
        return first

    plain, early = switches({}), switches({"circular": 40.0})
    assert plain["circular"][0] == early["circular"][0]  # the intersection hands over where it did
    assert early["roundabout"][0] < plain["roundabout"][0], (plain, early)
    step, end_node, left = early["roundabout"]
    assert "C" in end_node and 0.0 < left <= 40.0, early  # still on the curve block, within 40 m


def _navigation_on_block_ends(md_env, overrides, scenario="urban"):
    """A scripted drive with traffic 0 (first eval seed): per step the observation's two checkpoints, and
    whether the ego is on the last road of an intersection / curve / roundabout block with the route
    going on into another block."""
    from mope.envs.metadrive_backend import _BLOCK_KINDS, _route_block
    from mope.envs.layout import NAV
    from mope.envs.scenarios import load_scenario

    spec = load_scenario(scenario, {"traffic_density": 0.0, "metadrive": overrides})
    env = md_env(spec, split="eval")
    obs, _ = env.reset(options={"scenario_seed": spec.eval_seeds.start})
    nav, rows = env.metadrive.agent.navigation, []
    for _ in range(700):
        obs, _, term, trunc, info = env.step(env.scripted_action())
        here, ahead = nav.current_road, nav.next_road
        end = (ahead is not None and _route_block(here) != _route_block(ahead)
               and _route_block(here)[-1] in _BLOCK_KINDS)
        rows.append((obs[NAV][:5].copy(), obs[NAV][5:].copy(), end, info["segment"]))
        if term or trunc:
            break
    return rows


def test_metadrive_block_local_navigation_ends_the_route_at_the_blocks_exit(md_env):
    """``metadrive.block_local_navigation: true`` on urban X-C-O: on the last road of the junction and of
    the curve the second checkpoint repeats the first (MetaDrive's own view of a route's last road),
    where without the option it shows the next block; elsewhere the two differ as before."""
    urban = {"map": "XCO", "curve_radius": [20.0, 25.0], "curve_angle": [90.0, 135.0]}
    plain = _navigation_on_block_ends(md_env, urban)
    local = _navigation_on_block_ends(md_env, {**urban, "block_local_navigation": True})
    assert len(plain) == len(local)  # the scripted driver does not read the observation
    ends = [i for i, row in enumerate(local) if row[2]]
    assert {local[i][3] for i in ends} == {"intersection", "circular"}, "no step on the junction's or the curve's last road"
    for i in ends:
        assert np.array_equal(local[i][1], local[i][0])
    assert any(not np.allclose(plain[i][1], plain[i][0]) for i in ends)
    for i, (p, q) in enumerate(zip(plain, local)):
        if not q[2]:
            assert np.array_equal(p[0], q[0]) and np.array_equal(p[1], q[1]), i


def test_metadrive_block_local_navigation_leaves_a_one_block_scenario_as_it_was(md_env):
    """On the intersection scenario the route ends at the junction's exit: the option changes nothing."""
    plain = _navigation_on_block_ends(md_env, {}, "intersection")
    local = _navigation_on_block_ends(md_env, {"block_local_navigation": True}, "intersection")
    assert not any(row[2] for row in local)
    assert all(np.array_equal(p[1], q[1]) for p, q in zip(plain, local)) and len(plain) == len(local)


def test_bad_block_local_navigation_names_the_key():
    from mope.envs.metadrive_backend import block_local_navigation

    cfg = compose(["+experiment=case_generalization", "++scenarios.urban.metadrive.block_local_navigation=yes"])
    with pytest.raises(ConfigError, match="scenarios.urban.metadrive.block_local_navigation"):
        block_local_navigation(scenario_from_config(cfg, "urban"))


@pytest.mark.parametrize("handover,match", [
    ("[40.0]", "give a mapping"),
    ("{merge: 40.0}", "unknown block kind 'merge'"),
    ("{circular: -1.0}", "segment_handover.circular"),
])
def test_bad_segment_handover_names_the_key(handover, match):
    from mope.envs.metadrive_backend import segment_handover

    cfg = compose(["+experiment=case_generalization", f"++scenarios.urban.metadrive.segment_handover={handover}"])
    with pytest.raises(ConfigError, match="scenarios.urban.metadrive.segment_handover") as err:
        segment_handover(scenario_from_config(cfg, "urban"))
    assert match in str(err.value)


# ------------------------------------------------------------------- the scripted labeler (online labels)
class _Steady:
    """Drives straight on at a constant throttle (no traffic sense): an actor whose states the driver labels."""

    def act(self, obs, slots):
        return np.tile(np.array([0.05, 0.4], np.float32), (len(slots), 1))

    def begin_episode(self, slot):
        pass

    def end_episode(self, slot, result):
        pass


@pytest.mark.parametrize("rule, outcome", [(None, "crash"), (GapAcceptance(), "success")])
def test_the_scripted_labeler_drives_the_runners_episode_as_the_scorer_drives_it(rule, outcome):
    """Held-out intersection episode 100100 (tests/test_yielding.py): the bare IDM driver crashes in the left turn, the
    yielding one arrives. Driven through the runner with its online labels, the scripted labeler plays the very
    episode the demos scorer plays, to the step."""
    from mope.experts.demos import score_scripted_driver

    cfg = compose(["env=metadrive", "scenario=intersection"])
    spec = scenario_from_config(cfg)
    (ref,) = score_scripted_driver(cfg, "scripted" if rule is None else "gap_acceptance", episodes=1, offset=100,
                                   rule=rule)["per_episode"]
    labeler = ScriptedLabeler(rule)
    with EpisodeRunner("metadrive", num_workers=0) as runner:
        (res,) = runner.run(labeler, [(spec, 100100)], record_observations=True, progress=False,
                            privileged_label=labeler.privileged)
    assert ref["outcome"] == outcome and (res.success, res.crash) == (outcome == "success", outcome == "crash")
    assert res.length == ref["steps"] and res.labels.shape == (res.length, 2) == res.observations.shape[:1] + (2,)
    with pytest.raises(RuntimeError, match="privileged_label"):  # without the labels it cannot drive
        with EpisodeRunner("metadrive", num_workers=0) as runner:
            runner.run(labeler, [(spec, 100100)], progress=False, max_steps=2)


def test_online_labels_leave_the_episode_as_it_was_and_label_every_state_it_visits():
    """The driver is asked in every state of another actor's episode: that episode stays the same to the bit, and the
    first label is what the driver does in a fresh simulator at that seed's start."""
    from mope.envs.factory import make_gym_env

    spec = scenario_from_config(compose(["env=metadrive", "scenario=intersection"]))
    label = ScriptedAction(GapAcceptance())
    with EpisodeRunner("metadrive", num_workers=0) as runner:
        (plain,) = runner.run(_Steady(), [(spec, 100003)], record_observations=True, progress=False, max_steps=50)
        (labelled,) = runner.run(_Steady(), [(spec, 100003)], record_observations=True, progress=False, max_steps=50,
                                 privileged_label=label)
    assert plain.labels is None and labelled.labels.shape == (labelled.length, 2)
    assert (plain.length, plain.return_) == (labelled.length, labelled.return_)
    assert np.array_equal(plain.observations, labelled.observations)
    assert np.all(np.abs(labelled.labels) <= 1) and np.ptp(labelled.labels[:, 0]) > 0  # it steers, not constant
    env = make_gym_env(spec, backend="metadrive", split="eval")
    try:
        env.reset(options={"scenario_seed": 100003})
        assert np.array_equal(label(env), labelled.labels[0])
    finally:
        env.close()


def test_scripted_labels_are_the_recorded_actions_with_a_narrow_gaussian():
    labeler = ScriptedLabeler(GapAcceptance())
    rng = np.random.default_rng(2)
    acts = np.array([[0.0, 1.0], [-0.3, 0.5], [1.0, -1.0]], np.float32)
    fail = EpisodeResult("urban", 5, False, True, False, False, -1.0, 3, 0.2,
                         observations=rng.random((3, 259), dtype=np.float32), labels=acts)
    drive = EpisodeResult("urban", 5, True, False, False, False, 3.0, 2, 1.0,
                          observations=rng.random((2, 259), dtype=np.float32), labels=acts[:2] * 0.5)
    w = aggregate([fail], [drive], labeler)
    assert torch.equal(w["action"], torch.as_tensor(np.concatenate([acts, acts[:2] * 0.5])))
    assert torch.allclose(torch.tanh(w["action_loc"]), w["action"], atol=1e-4)
    assert torch.all(w["action_scale"] == ScriptedLabeler.SCALE)
    assert w["source"].tolist() == [POLICY_STATE] * 3 + [LABELER_STATE] * 2
    assert torch.equal(aggregate([fail], [], labeler, window=2)["action"], torch.as_tensor(acts[-2:]))
    with pytest.raises(ValueError, match="privileged_label"):
        aggregate([EpisodeResult("urban", 5, False, True, False, False, 0.0, 3, 0.0, observations=fail.observations)],
                  [], labeler)


def test_labeler_min_speed_leaves_out_the_labelers_standstills_only():
    """``labeler_min_speed`` drops the labeler's own states below that speed feature (its waits), with their labels and
    segments, and never the policy's states."""
    from mope.case_generalization import case_identity
    from mope.envs.layout import SPEED

    labeler = ScriptedLabeler(GapAcceptance())
    rng = np.random.default_rng(3)
    obs = rng.random((5, 259), dtype=np.float32)
    obs[:, SPEED] = [0.0, 0.3, 0.01, 0.5, 0.019]  # rows 0, 2, 4 stand still
    acts = np.array([[0.1, -1.0], [0.2, 0.5], [0.3, -1.0], [0.4, 0.8], [0.5, 1.0]], np.float32)
    segs = ["intersection", "circular", "roundabout", "roundabout", "circular"]
    fail = EpisodeResult("urban", 7, False, True, False, False, -1.0, 5, 0.2, observations=obs, labels=acts, segments=segs)
    drive = EpisodeResult("urban", 7, True, False, False, False, 3.0, 5, 1.0, observations=obs, labels=acts, segments=segs)
    w = aggregate([fail], [drive], labeler, labeler_min_speed=0.02)
    assert w["source"].tolist() == [POLICY_STATE] * 5 + [LABELER_STATE] * 2
    mine = w["source"] == LABELER_STATE
    assert torch.equal(w["observation"][mine], torch.as_tensor(obs[[1, 3]]))
    assert torch.equal(w["action"][mine], torch.as_tensor(acts[[1, 3]]))
    assert w["segment"][mine].tolist() == [segment_code("circular"), segment_code("roundabout")]
    assert torch.equal(aggregate([fail], [drive], labeler)["observation"][5:], torch.as_tensor(obs))  # default: all
    # Left at null the key matches a run made before it existed (it resumes); set, it is another run.
    base = ["+experiment=case_generalization", "env=highway", "case_generalization.labeler=scripted"]
    cfg = compose(base)
    check_config(cfg)
    urban = scenario_from_config(cfg, "urban")
    now = json.loads(json.dumps(case_identity(cfg, urban)))
    before = {**now, "case_generalization": {k: v for k, v in now["case_generalization"].items()
                                             if k != "labeler_min_speed"}}
    check_identity(Path("results.json"), before, now)
    with pytest.raises(ConfigError, match="differs in: case_generalization"):
        check_identity(Path("results.json"), before,
                       case_identity(compose([*base, "case_generalization.labeler_min_speed=0.02"]), urban))
    # So do session 46's earlier_iterations (at `reservoir`) and eval_labeler (a measurement, never in the identity).
    session45 = {**now, "case_generalization": {k: v for k, v in now["case_generalization"].items()
                                                if k != "earlier_iterations"}}
    assert "eval_labeler" not in now["case_generalization"]
    check_identity(Path("results.json"), session45, case_identity(
        compose([*base, "case_generalization.eval_labeler=false"]), urban))
    with pytest.raises(ConfigError, match="differs in: case_generalization"):
        check_identity(Path("results.json"), session45,
                       case_identity(compose([*base, "case_generalization.earlier_iterations=all"]), urban))
    for bad in ("0", "1.5", "true"):
        with pytest.raises(ConfigError, match="`case_generalization.labeler_min_speed`"):
            check_config(compose([*base, f"case_generalization.labeler_min_speed={bad}"]))


def test_the_scripted_labeler_config_its_rule_in_the_identity_and_bad_input_named(urban_labeler):
    from mope.case_generalization import case_identity

    base = ["+experiment=case_generalization", "env=metadrive", "case_generalization.labeler=scripted"]
    cfg = compose(base)
    check_config(cfg)
    labeler = make_labeler(cfg)
    assert isinstance(labeler, ScriptedLabeler) and labeler_paths(cfg) == {}
    assert labeler.rule == GapAcceptance(**to_container(cfg.case_generalization.gap_acceptance.metadrive))
    assert labeler.rule.pursuit == 0.6 and labeler.rule.roundabout_path_width == 5.0  # session 41's rule
    urban = scenario_from_config(cfg, "urban")
    other = compose([*base, "++case_generalization.gap_acceptance.metadrive.time_gap=2.5"])
    assert case_identity(cfg, urban)["labeler_rule"]["time_gap"] == 2.0
    assert case_identity(other, urban)["labeler_rule"]["time_gap"] == 2.5
    # A SAC labeler's run does not depend on the (unused) rule.
    sac = ["+experiment=case_generalization", f"case_generalization.labeler={urban_labeler}"]
    assert case_identity(compose(sac), urban) == case_identity(
        compose([*sac, "++case_generalization.gap_acceptance.metadrive.time_gap=2.5"]), urban)
    # Rule fields added after runs were written (session 41's runs lack roundabout_right_lane, rear_guard and
    # right_lane_from_entry) match those runs at their off value, and only there.
    now = json.loads(json.dumps(case_identity(cfg, urban)))
    s41_era = {**now, "labeler_rule": {k: v for k, v in now["labeler_rule"].items()
                                       if k not in ("rear_guard", "right_lane_from_entry")}}
    check_identity(Path("results.json"), s41_era, now)
    with pytest.raises(ConfigError, match="differs in: .*labeler_rule"):
        check_identity(Path("results.json"), s41_era, case_identity(
            compose([*base, "++case_generalization.gap_acceptance.metadrive.right_lane_from_entry=1"]), urban))
    # Another backend's entry decides nothing: the identity holds the run's own backend's rule only.
    assert case_identity(compose([*base, "++case_generalization.gap_acceptance.highway.time_gap=2.5"]), urban) == \
        case_identity(cfg, urban)
    with pytest.raises(ConfigError, match="`case_generalization.gap_acceptance.metadrive.tme_gap`"):
        check_config(compose([*base, "+case_generalization.gap_acceptance.metadrive.tme_gap=2"]))
    with pytest.raises(ConfigError, match="`case_generalization.gap_acceptance.metadrive`.*time_gap"):
        check_config(compose([*base, "++case_generalization.gap_acceptance.metadrive.time_gap=0"]))
    # A rule given flat (as before session 44) is refused with the key to write instead.
    with pytest.raises(ConfigError, match="one rule per backend.*`case_generalization.gap_acceptance.metadrive.time_gap"):
        check_config(compose([*base, "+case_generalization.gap_acceptance.time_gap=2.5"]))
    with pytest.raises(ConfigError, match="`case_generalization.gap_acceptance.metadrive` is missing"):
        check_config(compose([*base, "~case_generalization.gap_acceptance.metadrive"]))
    with pytest.raises(ConfigError, match="`case_generalization.labeler`.*toy"):
        check_config(compose(["+experiment=case_generalization", "env=toy", "case_generalization.labeler=scripted",
                              "case_generalization.renders=0"]))


def test_highway_envs_scripted_labeler_takes_its_own_rule_and_drives_the_runners_episode_as_the_scorer():
    """On highway-env the scripted labeler is highway-env's pure-pursuit driver with its own rule (session 44's rear
    guard; MetaDrive's S43 fields would be refused there); through the runner it plays the scorer's episode to the
    step."""
    from mope.envs.factory import make_gym_env
    from mope.experts.demos import score_scripted_driver

    base = ["+experiment=case_generalization", "env=highway", "scenario=urban", "case_generalization.labeler=scripted"]
    cfg = compose(base)
    check_config(cfg)
    labeler = make_labeler(cfg)
    assert isinstance(labeler, ScriptedLabeler) and labeler.rule == GapAcceptance(rear_guard=3.5)
    spec = scenario_from_config(cfg, "urban")
    bad = make_labeler(compose([*base, "+case_generalization.gap_acceptance.highway.pursuit=0.6"]))
    env = make_gym_env(spec, backend="highway", split="eval")
    try:
        env.reset(options={"scenario_seed": spec.eval_seeds.start})
        with pytest.raises(ConfigError, match="MetaDrive's driver only"):
            bad.privileged(env)
    finally:
        env.close()
    (ref,) = score_scripted_driver(cfg, "gap_acceptance", episodes=1, offset=0, rule=labeler.rule)["per_episode"]
    with EpisodeRunner("highway", num_workers=0) as runner:
        (res,) = runner.run(labeler, [(spec, spec.eval_seeds.start)], record_observations=True, progress=False,
                            privileged_label=labeler.privileged)
    assert ref["outcome"] == "success" and res.success and res.length == ref["steps"]
    assert res.labels.shape == (res.length, 2) and np.ptp(res.labels[:, 0]) > 0


def test_probe_seeds_come_from_urbans_train_range_never_its_eval_range():
    cfg = compose(["+experiment=case_generalization"])
    spec = scenario_from_config(cfg, "urban")
    for seed in range(3):
        for k in range(1, 4):
            seeds = probe_seeds(spec, 50, seed, k)
            assert len(set(seeds)) == 50
            assert all(s in spec.train_seeds and s not in spec.eval_seeds for s in seeds)
            assert seeds == probe_seeds(spec, 50, seed, k)
    assert probe_seeds(spec, 50, 0, 1) != probe_seeds(spec, 50, 0, 2)
    assert is_failure(EpisodeResult("urban", 0, False, False, False, True, 0.0, 1, 0.0))
    assert not is_failure(EpisodeResult("urban", 0, True, False, False, False, 0.0, 1, 1.0))


@pytest.mark.parametrize("override,key", [
    ("case_generalization.iterations=0", "case_generalization.iterations"),
    ("case_generalization.scenario=intersection", "case_generalization.scenario"),
    ("case_generalization.labeler=/nowhere/policy.pt", "case_generalization.labeler"),
    ("case_generalization.probe_episodes=6000", "case_generalization.probe_episodes"),
    ("case_generalization.eval_labeler=3", "case_generalization.eval_labeler"),
    ("case_generalization.earlier_iterations=everything", "case_generalization.earlier_iterations"),
])
def test_bad_case_generalization_config_names_the_key(override, key, urban_labeler):
    cfg = compose(["+experiment=case_generalization", f"case_generalization.labeler={urban_labeler}", override])
    with pytest.raises(ConfigError, match=f"`{key}`"):
        check_config(cfg)
    with pytest.raises(ConfigError, match="experiment=case_generalization"):
        check_config(compose(["stage=case_generalization"]))


# ------------------------------------------------------------------------------------ end to end
@pytest.mark.slow
def test_mope_iterations_grow_an_expert_each_and_aggregate_visited_failure_states(
        tmp_path, random_experts, urban_labeler):
    cfg = tiny(tmp_path, random_experts, urban_labeler, "case_generalization.renders=1")
    res = run_case_generalization(cfg, tmp_path / "hydra")
    its = res["iterations"]
    assert res["complete"] and res["format"] == "mope-continual-v1" and [it["iteration"] for it in its] == [0, 1, 2]
    assert all(0 <= it[k] <= 1 for it in its for k in ("success", "crash", "out_of_road"))
    # One stream task, then one new expert per trained iteration.
    assert all(it["trained"] for it in its[1:])
    assert [len(it["gate_weights"]) for it in its] == [1, 2, 3]
    assert [list(it.get("label_error", {})) for it in its] == [[], ["W_1"], ["W_1", "W_2"]]
    assert res["initial"]["success"] == [its[0]["success"]]
    assert [row[0] for row in res["matrices"]["success"]] == [its[1]["success"], its[2]["success"]]
    spec = scenario_from_config(cfg, "urban")
    out = tmp_path / "run"
    labeler = Labeler(urban_labeler)
    for k in (1, 2):
        it = its[k]
        assert all(s in spec.train_seeds and s not in spec.eval_seeds for s in it["probe_seeds"])
        assert it["failure_cases"] > 0 and set(it["failure_seeds"]) <= set(it["probe_seeds"])
        w = load_aggregated(out / "datasets" / f"W_{k}.pt")
        assert len(w) == it["dataset_size"] == it["policy_states"] + it["labeler_states"]
        assert torch.equal(w["action"], labeler.label(w["observation"])["action"])
        # The policy rows are the states π_{k-1} visited on its failure seeds: replay them.
        from mope.results import load_checkpoint
        from mope.stream_state import make_method, restore_policy
        from mope.stream_steps import PolicyActor

        path = out / "checkpoints" / f"iter_{k - 1}.pt"
        prev = load_checkpoint(path)
        method = make_method(cfg)
        method.load_state_dict(prev["method"])
        prev_policy = restore_policy(cfg, prev["policy"], path)
        prev_policy.eval()
        with EpisodeRunner("metadrive", num_workers=0) as runner:
            seen = runner.run(PolicyActor(prev_policy, method), [(spec, s) for s in it["failure_seeds"]],
                              record_observations=True, split="train", progress=False)
        visited = torch.as_tensor(np.concatenate([r.observations for r in seen]))
        assert torch.equal(w["observation"][w["source"] == POLICY_STATE], visited)
    assert (out / "fig7" / f"seed={its[1]['failure_seeds'][0]}_before.png").is_file()
    assert (out / "fig7" / f"seed={its[1]['failure_seeds'][0]}_after.png").is_file()
    assert json.loads((out / "results.json").read_text())["iterations"] == its


@pytest.mark.slow
def test_rerun_after_deleting_the_last_iteration_checkpoint_gives_identical_results(
        tmp_path, random_experts, urban_labeler, capsys):
    cfg = tiny(tmp_path, random_experts, urban_labeler, "method=er", "policy=mlp")
    full = run_case_generalization(cfg, tmp_path / "hydra")
    (tmp_path / "run" / "checkpoints" / "iter_2.pt").unlink()  # as if killed during the last iteration
    resumed = run_case_generalization(cfg, tmp_path / "hydra")
    assert "resuming" in capsys.readouterr().out
    for a, b in zip(untimed(resumed["iterations"]), untimed(full["iterations"]), strict=True):
        assert a == b, {k: (a.get(k), b.get(k)) for k in a | b if a.get(k) != b.get(k)}
    assert resumed["matrices"] == full["matrices"]


def test_a_finished_run_without_the_labelers_evaluation_gains_it_on_rerun_and_keeps_its_iterations(
        tmp_path, random_experts, capsys):
    """A record written with ``eval_labeler=false`` (or before the option existed) keeps its identity: rerunning its
    command with the option on resumes after the last iteration, measures only the labeler and adds ``labeler_eval``;
    a further rerun reads ``labeler_eval.json`` back rather than playing the episodes again."""
    base = ["case_generalization.iterations=1", "env=highway", "method=er", "policy=mlp"]
    off = tiny(tmp_path, random_experts, "scripted", *base, "case_generalization.eval_labeler=false")
    first = run_case_generalization(off, tmp_path / "hydra")
    assert "labeler_eval" not in first and not (tmp_path / "run" / "labeler_eval.json").exists()
    on = tiny(tmp_path, random_experts, "scripted", *base)
    second = run_case_generalization(on, tmp_path / "hydra")
    assert "resuming" in capsys.readouterr().out
    assert untimed(second["iterations"]) == untimed(first["iterations"])
    assert second["labeler_eval"]["episodes"] == 2 and 0 <= second["labeler_eval"]["success"] <= 1
    stored = json.loads((tmp_path / "run" / "labeler_eval.json").read_text())
    assert [e["seed"] for e in stored["episodes_detail"]] == [s for _, s in eval_jobs([scenario_from_config(on, "urban")], 2)]
    assert json.loads((tmp_path / "run" / "results.json").read_text())["labeler_eval"] == second["labeler_eval"]
    # label_error is recorded as each iteration ends; a record from before it gets it from the checkpoints.
    from mope.case_generalization import add_label_errors, prepare

    run = prepare(on, tmp_path / "hydra")
    recorded = [it.pop("label_error") for it in run.iterations[1:]]
    add_label_errors(run)
    assert [it["label_error"]["W_1"] for it in run.iterations[1:]] == pytest.approx([r["W_1"] for r in recorded])
    assert recorded[0]["W_1"] > 0
    stored["summary"]["success"] = 0.123  # a marker: the next rerun must take the file's figure, not play again
    (tmp_path / "run" / "labeler_eval.json").write_text(json.dumps(stored))
    assert run_case_generalization(on, tmp_path / "hydra")["labeler_eval"]["success"] == 0.123
    assert run_case_generalization(off, tmp_path / "hydra")["labeler_eval"]["success"] == 0.123  # kept, not measured
    (tmp_path / "run" / "labeler_eval.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="labeler_eval.json.*delete it"):
        run_case_generalization(on, tmp_path / "hydra")


def test_earlier_iterations_all_learns_every_earlier_w_in_full_and_resumes_to_the_same_run(
        tmp_path, random_experts, monkeypatch, capsys):
    """``earlier_iterations=all``: iteration k learns W_1 … W_k concatenated (earlier ones first); the default learns W_k
    alone. A rerun after losing the last checkpoint rebuilds the same training sets and results."""
    import mope.case_generalization as cg_mod

    learnt = []
    real = cg_mod.learn_task
    monkeypatch.setattr(cg_mod, "learn_task", lambda cfg, t, data, *a, **kw: (learnt.append((t, data.clone())),
                                                                             real(cfg, t, data, *a, **kw))[1])
    base = ["case_generalization.iterations=2", "env=highway", "method=er", "policy=mlp",
            "case_generalization.eval_labeler=false"]
    res = run_case_generalization(tiny(tmp_path, random_experts, "scripted", *base, f"continual.out_dir={tmp_path / 'all'}",
                                       "case_generalization.earlier_iterations=all"), tmp_path / "hydra")
    w1, w2 = (load_aggregated(tmp_path / "all" / "datasets" / f"W_{k}.pt") for k in (1, 2))
    assert [t for t, _ in learnt] == [1, 2]
    assert torch.equal(learnt[0][1]["observation"], w1["observation"])
    assert torch.equal(learnt[1][1]["observation"], torch.cat([w1["observation"], w2["observation"]]))
    assert torch.equal(learnt[1][1]["action"], torch.cat([w1["action"], w2["action"]]))
    assert res["iterations"][2]["training_rows"] == len(w1) + len(w2)
    (tmp_path / "all" / "checkpoints" / "iter_2.pt").unlink()
    resumed = run_case_generalization(tiny(tmp_path, random_experts, "scripted", *base, f"continual.out_dir={tmp_path / 'all'}",
                                           "case_generalization.earlier_iterations=all"), tmp_path / "hydra")
    assert "resuming" in capsys.readouterr().out
    assert untimed(resumed["iterations"]) == untimed(res["iterations"])
    assert torch.equal(learnt[-1][1]["observation"], learnt[1][1]["observation"])
    learnt.clear()
    default = run_case_generalization(tiny(tmp_path, random_experts, "scripted", *base), tmp_path / "hydra")
    w2_default = load_aggregated(tmp_path / "run" / "datasets" / "W_2.pt")
    assert torch.equal(learnt[1][1]["observation"], w2_default["observation"])
    assert default["iterations"][2]["training_rows"] == len(w2_default)


def untimed(iterations):
    """The iterations without wall-clock or CPU-time figures (they differ between two runs)."""
    timed = lambda k: k.endswith("seconds") or k == "samples_per_s"  # noqa: E731
    return [{**{k: v for k, v in it.items() if not timed(k)},
             "train_stats": {k: v for k, v in it.get("train_stats", {}).items() if not timed(k)}} for it in iterations]


@pytest.mark.parametrize("backend", [pytest.param("metadrive", marks=pytest.mark.slow), "highway"])
def test_the_scripted_labeler_labels_the_probes_failure_states_online_and_drives_their_seeds(tmp_path, random_experts,
                                                                                             backend):
    """labeler=scripted end to end, on both backends: W_1's policy rows are π_0's states on its failure seeds with the
    driver's action in each (replayed here with the runner's online labels), its labeler rows the driver's own
    episodes there."""
    from mope.results import load_checkpoint
    from mope.stream_state import make_method, restore_policy
    from mope.stream_steps import PolicyActor

    cfg = tiny(tmp_path, random_experts, "scripted", "case_generalization.iterations=1", f"env={backend}")
    res = run_case_generalization(cfg, tmp_path / "hydra")
    it = res["iterations"][1]
    assert res["complete"] and it["trained"] and it["failure_cases"] > 0
    w = load_aggregated(tmp_path / "run" / "datasets" / "W_1.pt")
    spec = scenario_from_config(cfg, "urban")
    path = tmp_path / "run" / "checkpoints" / "iter_0.pt"
    prev = load_checkpoint(path)
    method = make_method(cfg)
    method.load_state_dict(prev["method"])
    policy = restore_policy(cfg, prev["policy"], path)
    policy.eval()
    labeler = make_labeler(cfg)
    jobs = [(spec, s) for s in it["failure_seeds"]]
    with EpisodeRunner(backend, num_workers=0) as runner:
        seen = runner.run(PolicyActor(policy, method), jobs, record_observations=True, split="train", progress=False,
                          privileged_label=labeler.privileged)
        driven = runner.run(labeler, jobs, record_observations=True, split="train", progress=False,
                            privileged_label=labeler.privileged)
    for source, runs in ((POLICY_STATE, seen), (LABELER_STATE, driven)):
        rows = w["source"] == source
        assert torch.equal(w["observation"][rows], torch.as_tensor(np.concatenate([r.observations for r in runs])))
        assert torch.equal(w["action"][rows], torch.as_tensor(np.concatenate([r.labels for r in runs])))
    assert it["labeler_success"] == float(np.mean([r.success for r in driven]))
    # The labeler itself on the iterations' held-out episodes (Fig. 4's reference): replayed here the same way.
    with EpisodeRunner(backend, num_workers=0) as runner:
        own = runner.run(labeler, eval_jobs([spec], 2), progress=False, privileged_label=labeler.privileged)
    assert res["labeler_eval"]["episodes"] == 2
    assert res["labeler_eval"]["success"] == float(np.mean([r.success for r in own]))
    assert res["labeler_eval"]["env_steps"] == sum(r.length for r in own)
    # π_1's error on the W_1 it learnt, as the iteration row records it: ‖test-time action − label‖², mean over rows.
    path = tmp_path / "run" / "checkpoints" / "iter_1.pt"
    after = load_checkpoint(path)
    method.load_state_dict(after["method"])
    pi_1 = restore_policy(cfg, after["policy"], path)
    pi_1.eval()
    act = PolicyActor(pi_1, method).act(w["observation"].numpy(), list(range(len(w))))
    expected = float(((torch.as_tensor(act) - w["action"]) ** 2).sum(1).mean())
    assert list(it["label_error"]) == ["W_1"] and it["label_error"]["W_1"] == pytest.approx(expected, rel=1e-5)
    assert "label_error" not in res["iterations"][0]
    assert res["identity"]["labeler_rule"] == dataclasses.asdict(scripted_rule(cfg))
    assert res["identity"]["labeler_rule"]["pursuit"] == (0.6 if backend == "metadrive" else 0.0)
