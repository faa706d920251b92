"""Behaviour of the highway-env backend (mope/envs/highway_backend.py): contract, LiDAR, outcomes."""

import math

import numpy as np
import pytest

from mope.config import ConfigError
from mope.envs.factory import make_gym_env, make_torchrl_env
from mope.envs.layout import INFO_KEYS, LIDAR, LIDAR_RANGE_M, OBS_DIM
from mope.envs.scenarios import load_scenario

SCENARIOS = ("intersection", "circular", "roundabout", "urban")


def empty_env(name, **kw):
    return make_gym_env(load_scenario(name, {"traffic_density": 0.0}), backend="highway", **kw)


def add_vehicle(env, position, heading, speed=0.0):
    """Puts a plain (stationary) highway-env vehicle on the road."""
    from highway_env.vehicle.kinematics import Vehicle

    v = Vehicle(env.core.road, np.asarray(position, dtype=float), float(heading), speed)
    env.core.road.vehicles.append(v)
    return v


@pytest.mark.parametrize("name", SCENARIOS)
def test_torchrl_specs(name):
    from torchrl.envs.utils import check_env_specs

    env = make_torchrl_env(load_scenario(name), "highway", seed=0)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["next", "observation"].shape[-1] == OBS_DIM
    env.close()


@pytest.mark.parametrize("name", SCENARIOS)
def test_observation_and_reward_terms(name):
    env = make_gym_env(name, backend="highway")
    assert env.observation_space.shape == (OBS_DIM,) and env.action_space.shape == (2,)
    obs, info = env.reset(seed=1)
    assert set(INFO_KEYS) <= set(info) and info["scenario_seed"] in env.seed_range
    rng = np.random.default_rng(0)
    for _ in range(60):
        obs, reward, term, trunc, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        assert obs.shape == (OBS_DIM,) and obs.dtype == np.float32
        assert obs.min() >= 0.0 and obs.max() <= 1.0
        terms = float(info["reward_driving"]) + float(info["reward_speed"]) + float(info["reward_terminal"])
        assert reward == pytest.approx(terms, abs=1e-5)
        assert 0.0 <= info["route_completion"] <= 1.0
        if term or trunc:
            assert term != trunc
            obs, info = env.reset()
    env.close()


def test_scenario_seed_contract():
    env = empty_env("circular")
    with pytest.raises(ValueError, match="outside"):
        env.reset(options={"scenario_seed": env.seed_range.stop})
    _, info = env.reset(options={"scenario_seed": 7})
    assert info["scenario_seed"] == 7
    a = env.reset(seed=123)[1]["scenario_seed"]
    b = env.reset(seed=123)[1]["scenario_seed"]
    assert a == b


def test_same_scenario_seed_same_observations():
    actions = np.random.default_rng(3).uniform(-0.4, 1.0, (40, 2)).astype(np.float32)
    runs = []
    for _ in range(2):
        env = make_gym_env("roundabout", backend="highway")  # density 0.2: traffic on the ring
        obs, _ = env.reset(options={"scenario_seed": 11})
        seq = [obs]
        for a in actions:
            obs, *_ = env.step(a)
            seq.append(obs)
        runs.append(np.stack(seq))
        env.close()
    assert np.array_equal(runs[0], runs[1])
    env = make_gym_env("roundabout", backend="highway")
    other = env.reset(options={"scenario_seed": 12})[0]
    assert not np.array_equal(other, runs[0][0])


def test_lidar_front_vehicle_distance_and_road_edges():
    env = empty_env("intersection")
    obs, _ = env.reset(options={"scenario_seed": 0})
    ego = env.ego
    lidar = obs[LIDAR] * LIDAR_RANGE_M
    # on the single-lane south approach, centred: the right curb is half a lane away, the left one
    # (beyond the oncoming lane) one and a half lanes; clockwise beams: 60 = right, 180 = left.
    w = env.layout_options["lane_width"]
    assert lidar[60] == pytest.approx(w / 2, abs=0.1)
    assert lidar[180] == pytest.approx(1.5 * w, abs=0.1)
    assert lidar[0] > 30.0
    # a stopped car whose rear is 20 m ahead
    add_vehicle(env, ego.position + (20.0 + 2.5) * ego.direction, ego.heading)
    lidar = env.observe()[LIDAR] * LIDAR_RANGE_M
    for beam in (239, 0, 1):
        assert lidar[beam] == pytest.approx(20.0, abs=1.0)


def test_lidar_is_clockwise_seen_from_above():
    env = empty_env("intersection")
    env.reset(options={"scenario_seed": 0})
    ego = env.ego
    # put the ego in the middle of the junction on the straight-through lane, heading north
    lane = env.layout.net.get_lane(("ir0", "il2", 0))
    s = lane.length / 2
    ego.position = lane.position(s, 0.0)
    ego.heading = lane.heading_at(s)
    base = env.lidar()
    # 45° to the front right, with "right" taken from highway-env's own lane frame (positive lateral)
    add_vehicle(env, lane.position(s + 4.0, 4.0), ego.heading)
    hit = np.flatnonzero(env.lidar() < base - 0.5)
    assert len(hit) > 0
    assert abs(hit.mean() - 30) <= 6 and np.all(hit < 60), hit  # front right, not 210 (front left would be 210)


def test_action_convention_positive_steers_left():
    env = empty_env("roundabout")
    env.reset(options={"scenario_seed": 0})
    ego = env.ego
    p0, h0 = ego.position.copy(), ego.heading
    left = np.array([math.sin(h0), -math.cos(h0)])  # left of the nose in the y-down frame
    for _ in range(8):
        env.step(np.array([0.5, 1.0], np.float32))
    assert (ego.position - p0) @ left > 0.3
    v = ego.speed
    for _ in range(5):
        env.step(np.array([0.0, -1.0], np.float32))
    assert ego.speed < v and ego.speed >= 0.0


@pytest.mark.parametrize("name", ["intersection", "circular", "roundabout"])
def test_scripted_drive_reaches_destination(name):
    env = empty_env(name)
    for seed in (0, 1):
        env.reset(options={"scenario_seed": seed})
        for _ in range(env.spec_.horizon):
            obs, reward, term, trunc, info = env.step(env.scripted_action())
            if term or trunc:
                break
        assert info["success"] and term and not info["crash"] and not info["out_of_road"], (seed, dict(info))
        assert info["reward_terminal"] == env.spec_.reward.success_reward
        assert info["route_completion"] > 0.9


def test_left_turn_route_and_wrong_exit():
    env = empty_env("intersection")
    env.reset(options={"scenario_seed": 0})
    assert env.route[1] == ("ir0", "il1")  # south -> west: a left turn
    lane = env.layout.net.get_lane(("ir0", "il1", 0))
    assert not lane.clockwise  # counter-clockwise seen from above = left
    # driving straight on through the junction never arrives
    for _ in range(400):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.5], np.float32))
        if term or trunc:
            break
    assert term and not info["success"] and info["out_of_road"]


def test_crash_into_stopped_vehicle():
    env = empty_env("intersection")
    env.reset(options={"scenario_seed": 0})
    ego = env.ego
    add_vehicle(env, ego.position + 15.0 * ego.direction, ego.heading)
    for _ in range(100):
        _, reward, term, trunc, info = env.step(np.array([0.0, 1.0], np.float32))
        if term or trunc:
            break
    assert term and info["crash"] and not info["success"]
    assert info["reward_terminal"] == -env.spec_.reward.crash_penalty


def test_out_of_road_and_timeout():
    env = empty_env("circular")
    env.reset(options={"scenario_seed": 0})
    for _ in range(100):
        _, _, term, trunc, info = env.step(np.array([-1.0, 1.0], np.float32))
        if term or trunc:
            break
    assert term and info["out_of_road"]
    assert info["reward_terminal"] == -env.spec_.reward.out_of_road_penalty
    short = make_gym_env(load_scenario("circular", {"traffic_density": 0.0, "horizon": 5}), backend="highway")
    short.reset(seed=0)
    for _ in range(5):
        _, _, term, trunc, info = short.step(np.zeros(2, np.float32))
    assert trunc and not term and info["timeout"]


def test_traffic_density_maps_to_vehicle_count():
    counts = []
    for density in (0.0, 0.3, 1.0):
        env = make_gym_env(load_scenario("circular", {"traffic_density": density}), backend="highway")
        env.reset(options={"scenario_seed": 0})
        counts.append(len(env.core.road.vehicles) - 1)
    assert counts[0] == 0 and 0 < counts[1] < counts[2]
    assert counts[2] == min(24, len(env.layout.slots))


def test_urban_mixes_layouts():
    env = make_gym_env("urban", backend="highway")
    kinds = {env.reset(options={"scenario_seed": s})[1]["layout"] for s in range(12)}
    assert kinds == {"intersection", "circular", "roundabout"}


@pytest.mark.parametrize("override, key", [
    ({"bogus": 1}, "scenarios.roundabout.highway.bogus"),
    ({"lanes": 0}, "scenarios.roundabout.highway.lanes"),
    ({"radius": [30.0, 20.0]}, "scenarios.roundabout.highway.radius"),
    ({"npc_yield": "yes"}, "scenarios.roundabout.highway.npc_yield"),
])
def test_bad_highway_option_names_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        make_gym_env(load_scenario("roundabout", {"highway": override}), backend="highway")


def test_roundabout_npc_yield_predicts_routes_into_one_lane_roads():
    """RegulatedRoad predicts every vehicle along its route. highway-env's prediction keeps the current lane id
    into the next road, so from the ring's lane 1 into a one-lane exit it asks for a lane that does not exist
    (IndexError); with npc_yield the env's network uses a copy that falls back to lane 0 there."""
    from highway_env.road.road import RoadNetwork

    env = make_gym_env(load_scenario("roundabout", {"traffic_density": 0.0, "highway": {"npc_yield": True}}),
                       backend="highway")
    env.reset(options={"scenario_seed": 0})
    net = env.layout.net
    route, current = [("rx1", "xi1", None)], ("re0", "rx1", 1)
    assert len(net.graph["rx1"]["xi1"]) == 1 and len(net.graph["re0"]["rx1"]) == 2
    with pytest.raises(IndexError):
        RoadNetwork.position_heading_along_route(net, route, 1.0, 0.0, current)
    position, heading = net.position_heading_along_route(route, 1.0, 0.0, current)
    lane = net.get_lane(("rx1", "xi1", 0))
    assert np.allclose(position, lane.position(1.0, 0.0)) and heading == pytest.approx(lane.heading_at(1.0))
    env.close()


def test_roundabout_npc_yield_stops_an_entering_vehicle_for_ring_traffic():
    """With ``npc_yield`` an IDM vehicle about to enter the ring stops for a ring vehicle that would meet it at the
    merge, and drives on at its own IDM target speed once released; without it (the default) it never yields."""
    from highway_env.road.road import Road

    def play(npc_yield):
        env = make_gym_env(load_scenario("roundabout", {"traffic_density": 0.0, "highway": {"npc_yield": npc_yield}}),
                           backend="highway")
        env.reset(options={"scenario_seed": 0})
        road, rng = env.core.road, np.random.default_rng(0)
        approach = env.layout.net.get_lane(("ao1", "ai1", 0))
        entering = env._make_npc(road, ("ao1", "ai1", 0), approach.length - 6.0, rng)
        entering.speed = entering.target_speed
        ring_lane = env.layout.net.get_lane(("rx1", "re1", 1))  # the outer ring lane, into which arm 1 merges
        ring = env._make_npc(road, ("rx1", "re1", 1), max(ring_lane.length - 14.0, 0.0), rng)
        ring.speed = ring.target_speed
        road.vehicles += [entering, ring]
        yielded, released_speeds = False, []
        for _ in range(40):  # 4 s at 10 policy steps/s, the ego braking at its start
            env.step(np.array([0.0, -1.0], dtype=np.float32))
            if getattr(entering, "is_yielding", False):
                yielded = True
            elif yielded:
                released_speeds.append(entering.target_speed)
        env.close()
        return type(road), yielded, released_speeds, entering.mope_target_speed

    env = make_gym_env("roundabout", backend="highway")
    env.reset(options={"scenario_seed": 0})
    net = env.layout.net
    assert net.get_lane(("rx1", "re1", 1)).priority > net.get_lane(("ai1", "re1", 0)).priority  # the ring has right of way
    road_class, yielded, _, _ = play(False)
    assert road_class is Road and not yielded
    road_class, yielded, released, own_speed = play(True)
    assert issubclass(road_class, Road) and road_class is not Road
    assert yielded, "the entering vehicle never yielded to the ring vehicle"
    assert released and all(v == pytest.approx(own_speed) for v in released)


def test_bad_urban_sub_option_names_the_key():
    with pytest.raises(ConfigError, match=r"scenarios\.urban\.highway\.circular\.angle"):
        make_gym_env(load_scenario("urban", {"highway": {"circular": {"angle": "wide"}}}), backend="highway")


def test_render_returns_rgb_frame():
    env = empty_env("roundabout")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.std() > 1.0  # something is drawn
    env.close()


def test_one_map_protocol_keeps_the_layout_and_draws_the_traffic_per_episode():
    env = make_gym_env(load_scenario("roundabout", {"map_seed": 5}), backend="highway", split="eval")
    heldout = make_gym_env(load_scenario("roundabout"), backend="highway", split="eval")
    seen = {}
    for name, e in (("paper", env), ("heldout", heldout)):
        for k in (100000, 100001, 100000):
            e.reset(options={"scenario_seed": k})
            npcs = [tuple(np.round(v.position, 3)) for v in e.core.road.vehicles if v is not e.ego]
            seen.setdefault(name, []).append((tuple(np.round(e.ego.position, 3)), npcs))
    paper, held = seen["paper"], seen["heldout"]
    assert paper[0][0] == paper[1][0]  # the same layout and ego start on every episode
    assert paper[0][1] != paper[1][1] and paper[0] == paper[2]  # traffic per episode, reproducible
    assert held[0][0] != held[1][0]  # the held-out protocol draws the layout per episode


def test_lateral_reward_pays_less_for_progress_off_the_lane_centre():
    plain = make_gym_env(load_scenario("circular", {"traffic_density": 0.0}), backend="highway")
    lateral = make_gym_env(load_scenario("circular", {"traffic_density": 0.0, "reward": {"lateral": True}}),
                           backend="highway")
    pairs = []
    for env in (plain, lateral):
        env.reset(options={"scenario_seed": 3})
        drive = []
        for _ in range(30):  # accelerate while steering off the centre line
            _, _, term, trunc, info = env.step(np.array([0.3, 0.6]))
            drive.append(float(info["reward_driving"]))
            if term or trunc:
                break
        pairs.append(drive)
    n = min(len(p) for p in pairs)
    a, b = np.array(pairs[0][:n]), np.array(pairs[1][:n])
    assert np.all(b <= a + 1e-9) and np.any(b < a - 1e-6)
