"""Gap acceptance (mope/envs/yielding.py): the geometry of a conflict, and the yielding scripted
driver on MetaDrive's unprotected left turn."""

import numpy as np
import pytest

from mope.envs.yielding import GapAcceptance


def line(start, direction, length=60):
    """Points 1 m apart from ``start`` along unit ``direction``."""
    return np.asarray(start, float)[None] + np.arange(length)[:, None] * np.asarray(direction, float)[None]


# The ego drives east along y = 0 from the origin at 8 m/s; the conflict point is 20 m ahead.
EGO = line([0.0, 0.0], [1.0, 0.0])
RULE = GapAcceptance()


def crossing(distance_to_point, speed):
    """A vehicle driving south on x = 20 m, ``distance_to_point`` m before it crosses y = 0."""
    return line([20.0, float(distance_to_point)], [0.0, -1.0]), speed


def test_arrival_times_follow_the_go_profile():
    t = RULE.ego_arrival(0.0, 60)
    assert t[0] == 0 and np.all(np.diff(t) > 0)
    # From rest at go_accel: s = a t^2 / 2 until go_speed, then constant speed.
    s_acc = RULE.go_speed ** 2 / (2 * RULE.go_accel)
    k = int(s_acc) - 1
    assert t[k] == pytest.approx(np.sqrt(2 * k / RULE.go_accel))
    assert t[40] - t[30] == pytest.approx(10 / RULE.go_speed)
    # Faster than go_speed: it holds its own speed.
    assert RULE.ego_arrival(12.0, 10)[5] == pytest.approx(5 / 12.0)


def test_a_vehicle_reaching_the_crossing_at_the_same_time_is_a_conflict():
    t_ego = RULE.ego_arrival(9.0, 60)[20]  # ~2.2 s
    assert RULE.conflict(EGO, 9.0, EGO[0], [crossing(9.0 * t_ego, 9.0)])


def test_a_vehicle_far_from_the_crossing_is_no_conflict():
    t_ego = RULE.ego_arrival(9.0, 60)[20]
    late = 9.0 * (t_ego + 2 * RULE.time_gap)  # arrives two gaps after the ego has passed
    assert not RULE.conflict(EGO, 9.0, EGO[0], [crossing(late, 9.0)])


def test_the_oncoming_lane_beside_the_ego_is_no_conflict():
    oncoming = line([59.0, 3.5], [-1.0, 0.0])  # the next lane, 3.5 m to the side, towards the ego
    assert not RULE.conflict(EGO, 9.0, EGO[0], [(oncoming, 9.0)])


def test_standing_in_the_vehicles_path_it_goes_on():
    # The ego is on the crossing (x = 20): braking would leave it in the other vehicle's way.
    here = EGO[20:]
    assert not RULE.conflict(here, 3.0, here[0], [crossing(8.0, 9.0)])


def test_a_vehicle_at_rest_on_the_ego_route_blocks_it():
    assert RULE.conflict(EGO, 5.0, EGO[0], [crossing(1.0, 0.0)])


def test_with_a_stop_margin_it_drives_up_to_the_conflict_before_it_brakes():
    """``stop_margin``: a vehicle at rest across the route 20 m ahead stops the ego only once the
    crossing lies within its stopping distance plus the margin; 0 keeps the brake-anywhere rule."""
    rule = GapAcceptance(stop_margin=5.0, stop_decel=3.0)
    blocker = [crossing(1.0, 0.0)]
    assert RULE.conflict(EGO, 0.0, EGO[0], blocker)  # margin 0: it waits 20 m before the crossing
    assert not rule.conflict(EGO, 0.0, EGO[0], blocker)  # at rest: 0 + 5 m < 20 m, it moves up
    assert not rule.conflict(EGO, 8.0, EGO[0], blocker)  # 8^2 / 6 + 5 = 15.7 m < 20 m
    assert rule.conflict(EGO, 9.0, EGO[0], blocker)  # 81 / 6 + 5 = 18.5 m: from here on it brakes
    assert rule.conflict(EGO[14:], 0.0, EGO[14], blocker)  # 6 m before the crossing, at rest
    t_ego = rule.ego_arrival(9.0, 60)[20]
    assert rule.conflict(EGO, 9.0, EGO[0], [crossing(9.0 * t_ego, 9.0)])  # a moving conflict too
    with pytest.raises(ValueError, match="stop_margin"):
        GapAcceptance(stop_margin=-1.0)


def test_bad_parameters_name_the_field():
    with pytest.raises(ValueError, match="time_gap"):
        GapAcceptance(time_gap=0.0)


def _score(overrides, driver, seed_offset):
    from mope.config import compose
    from mope.experts.demos import score_scripted_driver

    return score_scripted_driver(compose(overrides), driver, episodes=1, offset=seed_offset)


def test_gap_acceptance_turns_a_left_turn_crash_into_an_arrival_on_metadrive():
    """Held-out episode 100100 of the fixed intersection: IDM alone drives into the traffic crossing
    its left turn; IDM with gap acceptance waits for a gap and arrives."""
    md = ["env=metadrive", "scenario=intersection"]
    plain = _score(md, "scripted", 100)
    assert plain["crash"] == 1.0 and plain["failed_seeds"] == [100100]
    (ep,) = plain["per_episode"]  # where it ended: in the junction, before the route's end
    assert (ep["seed"], ep["outcome"], ep["segment"]) == (100100, "crash", "intersection")
    assert 0 < ep["steps"] < 1000 and 0.0 < ep["route_completion"] < 1.0
    assert _score(md, "gap_acceptance", 100)["success"] == 1.0


def test_pure_pursuit_keeps_the_scripted_driver_on_the_road_through_urbans_roundabout():
    """Urban under protocol=paper (the XCO map of seed 5), held-out episode 100000: with MetaDrive's heading +
    lateral PID the yielding driver gets through the junction and the curve and leaves the road in the roundabout;
    steering by pure pursuit, at 5.5 m/s on the roundabout's roads, it arrives."""
    from mope.config import compose
    from mope.experts.demos import score_scripted_driver

    cfg = compose(["env=metadrive", "scenario=urban", "protocol=paper"])
    pid = score_scripted_driver(cfg, "gap_acceptance", episodes=1, rule=GapAcceptance(stop_margin=5.0))
    (ep,) = pid["per_episode"]
    assert (ep["outcome"], ep["segment"]) == ("out_of_road", "roundabout") and ep["route_completion"] > 0.5
    pursuit = GapAcceptance(stop_margin=5.0, pursuit=0.9, roundabout_speed=5.5)
    assert score_scripted_driver(cfg, "gap_acceptance", episodes=1, rule=pursuit)["success"] == 1.0


#: Session 41's rule for urban (experts/README.md, "Session 41").
_S41 = dict(stop_margin=5.0, pursuit=0.6, pursuit_min=3.0, roundabout_speed=5.5, lane_change_lookahead=3.0,
            curve_compensation=1.0, roundabout_decel=1.5, alongside_guard=2.0, roundabout_path_width=5.0)


@pytest.mark.parametrize("offset, old_outcome, old_segment", [(14, "out_of_road", "roundabout"), (16, "crash", "circular")])
def test_session_41s_driver_arrives_where_session_40s_leaves_the_road_or_crashes_at_the_roundabout(
        offset, old_outcome, old_segment):
    """Urban under protocol=paper, held-out episodes 100014 and 100016: session 40's pure-pursuit driver (look-ahead
    0.9 s) leaves the road at the roundabout's entry, or is hit on the road before it; with session 41's options (a
    shorter look-ahead with curve compensation, slowing down towards the roundabout, dropping back from a vehicle
    alongside, wider conflict paths while entering) it arrives."""
    from mope.config import compose
    from mope.experts.demos import score_scripted_driver

    cfg = compose(["env=metadrive", "scenario=urban", "protocol=paper"])
    old = score_scripted_driver(cfg, "gap_acceptance", episodes=1, offset=offset,
                                rule=GapAcceptance(stop_margin=5.0, pursuit=0.9, roundabout_speed=5.5))
    (ep,) = old["per_episode"]
    assert (ep["seed"], ep["outcome"], ep["segment"]) == (100000 + offset, old_outcome, old_segment)
    assert 0.5 < ep["route_completion"] < 0.7  # it got through the junction and the curve
    new = score_scripted_driver(cfg, "gap_acceptance", episodes=1, offset=offset, rule=GapAcceptance(**_S41))
    assert new["success"] == 1.0


def test_session_41s_options_are_checked():
    from mope.config import ConfigError

    for name in ("lane_change_lookahead", "curve_compensation", "roundabout_decel", "alongside_guard",
                 "roundabout_path_width"):
        with pytest.raises(ConfigError, match=rf"gap_acceptance`.*{name} must be >= 0"):
            GapAcceptance.from_config({name: -1})
    for name, needs in (("lane_change_lookahead", "pursuit"), ("curve_compensation", "pursuit"),
                        ("roundabout_decel", "roundabout_speed")):
        with pytest.raises(ConfigError, match=rf"{name} acts only with {needs} > 0"):
            GapAcceptance.from_config({name: 1.0})
    assert GapAcceptance(**_S41).roundabout_path_width == 5.0


def test_gap_acceptance_turns_a_left_turn_crash_into_an_arrival_on_highway_env():
    """highway-env's pure-pursuit driver crashes on held-out intersection episode 100101; with gap
    acceptance it arrives."""
    hw = ["env=highway", "scenario=intersection"]
    assert _score(hw, "scripted", 101)["crash"] == 1.0
    assert _score(hw, "gap_acceptance", 101)["success"] == 1.0


def test_a_backend_without_a_scripted_driver_names_the_key():
    from mope.config import ConfigError

    with pytest.raises(ConfigError, match="env"):
        _score(["env=toy", "scenario=intersection"], "gap_acceptance", 0)
    with pytest.raises(ConfigError, match="--driver"):
        _score(["env=highway", "scenario=intersection"], "idm", 0)


def test_the_rule_from_config_names_the_key():
    """``expert.demonstrations.gap_acceptance``: the fields given replace the defaults; an unknown
    field, a non-number or a bad value is a ConfigError naming the key."""
    from mope.config import ConfigError

    assert GapAcceptance.from_config({}) == GapAcceptance()
    assert GapAcceptance.from_config({"time_gap": 1.5, "brake": -0.5}) == GapAcceptance(time_gap=1.5, brake=-0.5)
    for bad, match in (({"gap": 1.0}, r"gap_acceptance\.gap`.*no field"), ({"brake": "hard"}, r"brake`.*number"),
                       ({"radius": 0}, r"gap_acceptance`.*radius must be > 0")):
        with pytest.raises(ConfigError, match=match):
            GapAcceptance.from_config(bad)


def test_the_demonstrator_cli_takes_the_rule_from_the_config(capsys):
    """``python -m mope.experts.demos``: a bad rule key exits with status 2 and a one-line message."""
    from mope.experts.demos import main

    with pytest.raises(SystemExit) as exc:
        main(["--driver", "gap_acceptance", "--episodes", "1", "env=highway", "scenario=intersection",
              "+expert.demonstrations.gap_acceptance.gap=1"])
    assert exc.value.code == 2
    assert "mope: config key `expert.demonstrations.gap_acceptance.gap`" in capsys.readouterr().err


def test_the_turn_speed_limit_cuts_the_throttle_above_it_and_brakes_above_it_plus_one():
    rule = GapAcceptance(turn_speed=5.5)
    assert rule.turn_throttle(0.8, 5.0) == 0.8  # below the limit: the driver's own throttle
    assert rule.turn_throttle(0.8, 6.0) == 0.0 and rule.turn_throttle(-0.5, 6.0) == -0.5  # never more throttle
    assert rule.turn_throttle(0.8, 7.0) == -0.3
    assert GapAcceptance().turn_throttle(0.8, 20.0) == 0.8  # 0: off
    from mope.config import ConfigError

    with pytest.raises(ConfigError, match=r"gap_acceptance`.*turn_speed must be >= 0"):
        GapAcceptance.from_config({"turn_speed": -1})
    with pytest.raises(ConfigError, match=r"gap_acceptance`.*turn_approach must be > 0"):
        GapAcceptance.from_config({"turn_approach": 0})
    for bad, match in (({"pursuit": -0.5}, "pursuit must be >= 0"), ({"roundabout_speed": -1}, "roundabout_speed must be >= 0"),
                       ({"pursuit_min": 0}, "pursuit_min must be > 0")):
        with pytest.raises(ConfigError, match=rf"gap_acceptance`.*{match}"):
            GapAcceptance.from_config(bad)


def _right_turn_speeds(rule: GapAcceptance, seed: int = 100100):
    """The scripted driver's speeds (m/s) on the turning lane of MetaDrive's right exit, without traffic."""
    from mope.config import compose, to_container
    from mope.envs.factory import make_gym_env
    from mope.envs.scenarios import scenario_from_config

    cfg = compose(["env=metadrive", "scenario=intersection", "scenarios.intersection.metadrive.destination=1X0_1_",
                   "scenarios.intersection.traffic_density=0"])
    env_cfg = to_container(cfg.env)
    backend = env_cfg.pop("backend")
    env = make_gym_env(scenario_from_config(cfg), backend=backend, split="eval", env_cfg=env_cfg)
    speeds, info = [], {}
    try:
        env.reset(options={"scenario_seed": seed})
        md = env.unwrapped
        for _ in range(600):
            _, _, terminated, truncated, info = env.step(md.scripted_action(gap_acceptance=rule))
            if md.near_turn(0.0):  # on the turning lane itself
                speeds.append(float(md.metadrive.agent.speed))
            if terminated or truncated:
                break
    finally:
        env.close()
    return speeds, bool(info.get("success"))


def test_the_turn_speed_limit_slows_metadrives_driver_on_a_right_turn_and_it_still_arrives():
    """Without the limit the IDM driver takes the right turn at about 30 km/h; with ``turn_speed=5.5`` it holds
    the turn near 20 km/h, and arrives either way."""
    fast, arrived_fast = _right_turn_speeds(GapAcceptance())
    slow, arrived_slow = _right_turn_speeds(GapAcceptance(turn_speed=5.5))
    assert fast and slow and arrived_fast and arrived_slow
    assert max(fast) > 7.5 and max(slow) < 6.5


def test_the_metadrive_only_driver_options_are_refused_on_highway_env():
    from mope.config import ConfigError, compose
    from mope.experts.demos import score_scripted_driver

    with pytest.raises(ConfigError, match=r"gap_acceptance\.turn_speed`.*MetaDrive"):
        score_scripted_driver(compose(["env=highway", "scenario=intersection"]), "gap_acceptance", episodes=1,
                              rule=GapAcceptance(turn_speed=5.0))
    from mope.envs.yielding import METADRIVE_ONLY

    for name in METADRIVE_ONLY:
        # the options that refine pursuit or roundabout_speed come with it, and the first one set is named
        needs = {"lane_change_lookahead": "pursuit", "curve_compensation": "pursuit", "roundabout_decel": "roundabout_speed",
                 "right_lane_from_entry": "roundabout_right_lane"}
        values = {name: 1.0, **({needs[name]: 1.0} if name in needs else {})}
        named = next(n for n in METADRIVE_ONLY if n in values)
        with pytest.raises(ConfigError, match=rf"gap_acceptance\.{named}`.*MetaDrive"):
            score_scripted_driver(compose(["env=highway", "scenario=intersection"]), "gap_acceptance", episodes=1,
                                  rule=GapAcceptance(**values))


def test_the_scorer_rebuilds_the_simulator_for_every_episode_so_an_episode_depends_only_on_its_seed():
    """Urban under protocol=paper, held-out seed 100022 played alone and second after seed 100021: with a fresh
    simulator per episode (the default, as the evaluation runner does) the two are the same episode; in one reused
    simulator MetaDrive's carried-over physics state moves its route completion (here by ~1e-7)."""
    from mope.config import compose
    from mope.experts.demos import score_scripted_driver

    cfg = compose(["env=metadrive", "scenario=urban", "protocol=paper"])
    rule = GapAcceptance(stop_margin=5.0, pursuit=0.6, pursuit_min=3.0, roundabout_speed=5.5)
    (alone,) = score_scripted_driver(cfg, "gap_acceptance", episodes=1, offset=22, rule=rule)["per_episode"]
    second = score_scripted_driver(cfg, "gap_acceptance", episodes=2, offset=21, rule=rule)["per_episode"][1]
    assert second == alone and alone["seed"] == 100022
    reused = score_scripted_driver(cfg, "gap_acceptance", episodes=2, offset=21, rule=rule, fresh_env=False)["per_episode"][1]
    assert reused["seed"] == 100022 and reused["route_completion"] != alone["route_completion"]


def test_keeping_right_at_the_roundabout_turns_session_41s_entry_crash_into_an_arrival():
    """Urban under protocol=paper, held-out episode 100002: S41's driver enters the roundabout in the inner lane and is
    hit there by traffic leaving the ring, which runs wide over the centre line (experts/README.md, "Session 43").
    With ``roundabout_right_lane`` the ego changes to the outer lane before the roundabout, keeps to it through the
    entry and the ring, and arrives."""
    from mope.config import compose
    from mope.envs.factory import make_gym_env
    from mope.envs.metadrive_backend import _roundabout_node
    from mope.envs.scenarios import scenario_from_config
    from mope.experts.demos import score_scripted_driver

    cfg = compose(["env=metadrive", "scenario=urban", "protocol=paper"])
    old = score_scripted_driver(cfg, "gap_acceptance", episodes=1, offset=2, rule=GapAcceptance(**_S41))
    (ep,) = old["per_episode"]
    assert (ep["seed"], ep["outcome"]) == (100002, "crash")
    assert 0.55 < ep["route_completion"] < 0.65  # at the roundabout's entry

    rule = GapAcceptance(**_S41, roundabout_right_lane=1.0)
    env_cfg = dict(cfg.env)
    backend = env_cfg.pop("backend")
    env = make_gym_env(scenario_from_config(cfg), backend=backend, split="eval", env_cfg=env_cfg)
    try:
        env.reset(seed=100002, options={"scenario_seed": 100002})
        entry_lanes = []  # (lane index, number of lanes of its road) on each step on a roundabout's entry road
        while True:
            ego = env.unwrapped._env.agent
            index = ego.lane_index
            if not _roundabout_node(index[0]) and _roundabout_node(index[1]):
                entry_lanes.append((index[2], len(ego.navigation.current_ref_lanes)))
            _, _, terminated, truncated, info = env.step(env.unwrapped.scripted_action(gap_acceptance=rule))
            if terminated or truncated:
                break
    finally:
        env.close()
    assert info["success"]
    assert len(entry_lanes) > 10
    assert all(k == n - 1 for k, n in entry_lanes), entry_lanes  # the outer lane all the way in


def test_keeping_right_only_from_the_entry_road_is_too_late_for_seed_100002():
    """Session 44's ``right_lane_from_entry`` (keep right only from the roundabout's entry road on): episode 100002,
    which S43 arrives on (the test above), ends at the entry again as S41's does: the change to the outer lane comes too
    late (0.76 of seeds 100000-100049 against S43's 0.96, experts/README.md, "Session 44")."""
    from mope.config import compose
    from mope.experts.demos import score_scripted_driver

    cfg = compose(["env=metadrive", "scenario=urban", "protocol=paper"])
    rule = GapAcceptance(**_S41, roundabout_right_lane=1.0, right_lane_from_entry=1.0)
    (ep,) = score_scripted_driver(cfg, "gap_acceptance", episodes=1, offset=2, rule=rule)["per_episode"]
    assert (ep["seed"], ep["outcome"], ep["segment"]) == (100002, "crash", "roundabout")
    assert 0.55 < ep["route_completion"] < 0.65  # at the roundabout's entry


def test_roundabout_right_lane_is_checked_and_off_by_default():
    from mope.config import ConfigError

    assert GapAcceptance().roundabout_right_lane == 0.0
    with pytest.raises(ConfigError, match=r"gap_acceptance`.*roundabout_right_lane must be >= 0"):
        GapAcceptance.from_config({"roundabout_right_lane": -1})
    # session 44's refinement acts only with it
    assert GapAcceptance().right_lane_from_entry == 0.0
    with pytest.raises(ConfigError, match=r"right_lane_from_entry acts only with roundabout_right_lane"):
        GapAcceptance.from_config({"right_lane_from_entry": 1})
    assert GapAcceptance(roundabout_right_lane=1, right_lane_from_entry=1).right_lane_from_entry == 1.0


# ------------------------------------------------- session 44: highway-env's rear guard (no stopping in front of traffic)
def behind(gap, speed):
    """A vehicle on the ego's line, ``gap`` m behind its position (the origin), driving east at ``speed``."""
    return line([-float(gap), 0.0], [1.0, 0.0]), speed


def test_a_fast_vehicle_close_behind_is_a_rear_threat_and_a_far_slow_or_leading_one_is_not():
    guard = GapAcceptance(rear_guard=1.5)
    ego = np.zeros(2)
    # 10 m behind at 7 m/s, the ego at rest: (10 - 5) / 7 = 0.71 s < 1.5 s
    assert guard.rear_threat(0.0, ego, [behind(10, 7.0)])
    # 30 m behind: (30 - 5) / 7 = 3.6 s
    assert not guard.rear_threat(0.0, ego, [behind(30, 7.0)])
    # as fast as the ego (no closing), or ahead of it and driving away, or beside it (3.5 m to the side)
    assert not guard.rear_threat(7.0, ego, [behind(10, 7.0)])
    assert not guard.rear_threat(0.0, ego, [(line([10.0, 0.0], [1.0, 0.0]), 7.0)])
    assert not guard.rear_threat(0.0, ego, [(line([-10.0, 3.5], [1.0, 0.0]), 7.0)])
    # off by default, and checked
    assert not GapAcceptance().rear_threat(0.0, ego, [behind(10, 7.0)])
    with pytest.raises(ValueError, match="rear_guard"):
        GapAcceptance(rear_guard=-1.0)


def test_the_highway_only_rear_guard_is_refused_on_metadrive():
    from mope.config import ConfigError, compose
    from mope.experts.demos import score_scripted_driver

    with pytest.raises(ConfigError, match=r"gap_acceptance\.rear_guard`.*highway-env"):
        score_scripted_driver(compose(["env=metadrive", "scenario=intersection"]), "gap_acceptance", episodes=1,
                              rule=GapAcceptance(rear_guard=1.5))


def test_the_rear_guard_turns_a_rear_end_crash_at_a_highway_roundabout_entry_into_an_arrival():
    """Held-out urban episode 100034 of highway-env (its roundabout layout): the yielding driver stops on the entry arc
    for ring traffic and the car behind, which sees it only ~8 m before, runs into it; with the rear guard the driver
    goes on instead and arrives."""
    from mope.config import compose
    from mope.experts.demos import score_scripted_driver

    cfg = compose(["env=highway", "scenario=urban"])
    plain = score_scripted_driver(cfg, "gap_acceptance", episodes=1, offset=34)
    guarded = score_scripted_driver(cfg, "gap_acceptance", episodes=1, offset=34, rule=GapAcceptance(rear_guard=3.5))
    assert plain["crash"] == 1.0 and plain["per_episode"][0]["segment"] == "roundabout"
    assert guarded["success"] == 1.0
