"""The scenarios on MetaDrive: specs, observation layout, LiDAR, reward, outcomes, seeding."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from mope.envs import LIDAR, LIDAR_BEAMS, OBS_DIM, INFO_KEYS, load_scenario, make_torchrl_env

SCENARIOS = ["intersection", "circular", "roundabout", "urban"]


@pytest.mark.parametrize("name", SCENARIOS)
def test_check_env_specs(name):
    from torchrl.envs.utils import check_env_specs

    env = make_torchrl_env(load_scenario(name), backend="metadrive", seed=0)
    try:
        check_env_specs(env)
        td = env.rollout(20)
        obs = td["next", "observation"]
        assert obs.shape == (20, OBS_DIM) and obs.dtype.is_floating_point
        assert obs.min() >= 0.0 and obs.max() <= 1.0
        for key in INFO_KEYS:
            assert ("next", key) in td.keys(True)
    finally:
        env.close()


def test_reward_terms_add_up(md_env):
    env = md_env("intersection")
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    total_terms, total = 0.0, 0.0
    for _ in range(200):
        _, reward, term, trunc, info = env.step(np.array([rng.uniform(-0.3, 0.3), 1.0]))
        parts = info["reward_driving"] + info["reward_speed"] + info["reward_terminal"]
        assert reward == pytest.approx(float(parts), abs=1e-4)
        total += reward
        total_terms += float(parts)
        if term or trunc:
            assert info["reward_terminal"] != 0.0  # crash, out of road or arrival all pay R_t
            break
    assert total == pytest.approx(total_terms, abs=1e-3)


def test_reward_coefficients_come_from_the_spec(md_env):
    scale = {"c1": 2.0, "c2": 0.0, "success_reward": 10.0, "crash_penalty": 5.0, "out_of_road_penalty": 5.0}
    env = md_env("circular", reward=scale)
    env.reset(seed=0)
    for _ in range(20):
        _, reward, *_, info = env.step(np.array([0.0, 1.0]))
        assert info["reward_speed"] == 0.0
    assert info["reward_driving"] > 0.0


@pytest.mark.parametrize("name", ["intersection", "circular"])
def test_scripted_drive_reaches_destination(md_env, name):
    env = md_env(name, traffic_density=0.0)
    env.reset(seed=0)
    for _ in range(1000):
        _, _, term, trunc, info = env.step(env.scripted_action())
        if term or trunc:
            break
    assert bool(info["success"]) and not info["crash"] and not info["out_of_road"]
    assert info["route_completion"] > 0.9


def test_left_turn_destination(md_env):
    env = md_env("intersection", traffic_density=0.0)
    env.reset(seed=3)
    nav = env.metadrive.agent.navigation
    assert nav.final_lane.index[1] == "1X2_1_"  # MetaDrive's left exit of the X block


@pytest.mark.parametrize("follow", [False, True])
def test_only_the_ego_drives_to_the_left_exit_unless_traffic_follows_it(md_env, follow):
    """The intersection's destination is the ego's alone: the oncoming stream keeps MetaDrive's own
    routes (straight across the left turn, out through the start block). Before session 16 it was
    the global vehicle_config, so every traffic vehicle that could drove into the ego's exit; the
    key ``traffic_follows_ego_destination: true`` keeps that behaviour for old results."""
    spec = load_scenario("intersection", {"traffic_density": 0.3,
                                          "metadrive": {"traffic_follows_ego_destination": follow}})
    env = md_env(spec, split="eval")
    env.reset(options={"scenario_seed": spec.eval_seeds.start})
    traffic = env.metadrive.engine.traffic_manager
    for _ in range(150):  # trigger-mode traffic appears as the ego reaches the block
        _, _, term, trunc, _ = env.step(env.scripted_action())
        if term or trunc or len(traffic.spawned_objects) >= 3:
            break
    assert env.metadrive.agent.navigation.final_lane.index[1] == "1X2_1_"
    ends = {v.navigation.checkpoints[-1] for v in traffic.spawned_objects.values()}
    oncoming = [v.navigation.checkpoints for v in traffic.spawned_objects.values()
                if v.navigation.checkpoints[0] == "-1X1_1_"]
    assert oncoming, "no vehicle came from the opposite arm"
    if follow:
        assert all(route[-1] == "1X2_1_" for route in oncoming), oncoming
    else:
        assert "1X2_1_" not in ends, ends
        assert all(route[-1] == "->>" for route in oncoming), oncoming  # straight through, out the start


def test_bad_traffic_follows_ego_destination_names_the_key(md_env):
    from mope.config import ConfigError

    spec = load_scenario("intersection", {"metadrive": {"traffic_follows_ego_destination": "yes"}})
    with pytest.raises(ConfigError, match="scenarios.intersection.metadrive.traffic_follows_ego_destination"):
        md_env(spec)


def test_driving_into_a_vehicle_reports_crash(md_env):
    from metadrive.component.vehicle.vehicle_type import DefaultVehicle

    env = md_env("circular", traffic_density=0.0)
    env.reset(seed=0)
    md = env.metadrive
    ego = md.agent
    long0, _ = ego.lane.local_coordinates(ego.position)
    md.engine.spawn_object(DefaultVehicle, random_seed=0, vehicle_config=dict(
        spawn_lane_index=ego.lane.index, spawn_longitude=long0 + 15.0, enable_reverse=False))
    for _ in range(100):
        _, reward, term, trunc, info = env.step(np.array([0.0, 1.0]))
        if term or trunc:
            break
    assert bool(info["crash"]) and term and not info["success"]
    assert info["reward_terminal"] == -5.0


def _spawn_ahead(env, longitude, lane_offset=0):
    from metadrive.component.vehicle.vehicle_type import DefaultVehicle

    md = env.metadrive
    ego = md.agent
    lane = ego.lane
    long0, _ = lane.local_coordinates(ego.position)
    index = (lane.index[0], lane.index[1], lane.index[2] + lane_offset)
    return md.engine.spawn_object(DefaultVehicle, random_seed=0, vehicle_config=dict(
        spawn_lane_index=index, spawn_longitude=long0 + longitude, enable_reverse=False))


def test_lidar_sees_vehicle_ahead_at_its_distance(md_env):
    env = md_env("circular", traffic_density=0.0)
    env.reset(seed=0)
    other = _spawn_ahead(env, 20.0)
    obs, *_ = env.step(np.array([0.0, -1.0]))
    lidar_m = obs[LIDAR] * 50.0
    ego = env.metadrive.agent
    gap = np.linalg.norm(np.subtract(other.position, ego.position)) - other.LENGTH / 2
    front = np.r_[lidar_m[-1], lidar_m[:2]]
    assert abs(front.min() - gap) < 1.0
    assert lidar_m.argmin() in (0, 1, LIDAR_BEAMS - 1)
    assert (lidar_m[60:180] > 49.0).all()  # nothing behind or beside


def test_lidar_beams_run_clockwise(md_env):
    env = md_env("circular", traffic_density=0.0)
    env.reset(seed=0)
    ego = env.metadrive.agent
    # The lane with index +1 lies on one side; find which from the geometry, then check that the
    # beam that hits it is the clockwise-numbered one.
    other = _spawn_ahead(env, 10.0, lane_offset=1)
    obs, *_ = env.step(np.array([0.0, -1.0]))
    rel = np.subtract(other.position, ego.position)
    ccw = np.arctan2(rel[1], rel[0]) - ego.heading_theta  # MetaDrive's world frame: y to the left
    expected = int(round((-np.degrees(ccw)) % 360 / (360 / LIDAR_BEAMS))) % LIDAR_BEAMS
    lidar_m = obs[LIDAR] * 50.0
    hit = int(lidar_m.argmin())
    assert min(abs(hit - expected), LIDAR_BEAMS - abs(hit - expected)) <= 3
    mirrored = (LIDAR_BEAMS - expected) % LIDAR_BEAMS
    assert min(abs(hit - mirrored), LIDAR_BEAMS - abs(hit - mirrored)) > 10


def test_same_seed_same_observations(md_env):
    def trajectory():
        env = md_env("roundabout")
        obs, _ = env.reset(seed=7)
        seq = [obs]
        for i in range(40):
            obs, *_ = env.step(np.array([0.1 * np.sin(i / 5), 0.5]))
            seq.append(obs)
        return np.stack(seq), env.scenario_seed

    a, seed_a = trajectory()
    b, seed_b = trajectory()
    assert seed_a == seed_b
    np.testing.assert_array_equal(a, b)


def test_splits_use_disjoint_seed_ranges(md_env):
    spec = load_scenario("intersection")
    env = md_env("intersection", split="eval")
    for s in range(5):
        env.reset(seed=s)
        assert env.scenario_seed in spec.eval_seeds and env.scenario_seed not in spec.train_seeds
    with pytest.raises(ValueError, match="eval_seeds"):
        env.reset(options={"scenario_seed": spec.train_seeds.start})


def test_gymnasium_id():
    import gymnasium as gym

    env = gym.make("mope/circular-v0", backend="metadrive")
    try:
        obs, info = env.reset(seed=0)
        assert obs.shape == (OBS_DIM,)
        assert env.observation_space.contains(obs)
    finally:
        env.close()


def test_runs_with_no_assets_and_no_network(tmp_path):
    """MetaDrive never downloads its assets: run it with every socket connect refused."""
    script = textwrap.dedent("""
        import os, socket
        def refuse(*a, **k):
            raise OSError("network disabled by test")
        socket.socket.connect = refuse
        socket.create_connection = refuse
        import numpy as np
        from metadrive.engine.asset_loader import AssetLoader
        from mope.envs import make_gym_env
        assert not os.path.exists(AssetLoader.asset_path), AssetLoader.asset_path
        env = make_gym_env("roundabout", backend="metadrive")
        obs, _ = env.reset(seed=0)
        for _ in range(10):
            obs, *_ = env.step(np.zeros(2))
        env.close()
        assert not os.path.exists(AssetLoader.asset_path)
        print("OK", obs.shape)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert out.returncode == 0, out.stderr[-2000:]
    assert "OK (259,)" in out.stdout


def test_one_map_protocol_keeps_the_map_and_draws_the_traffic_per_episode(md_env):
    """map_seed (protocol=paper): every episode on the map of seed 5, the episode's seed draws the
    traffic, and the same episode seed gives the same traffic again."""
    env = md_env("intersection", split="eval", map_seed=5, traffic_density=0.2)
    seen = []
    for k in (100000, 100001, 100000):
        env.reset(options={"scenario_seed": k})
        md = env.metadrive
        lanes = sorted(tuple(np.round(lane.position(0.0, 0.0), 2)) for lane in md.current_map.road_network.get_all_lanes())
        npcs = sorted(tuple(np.round(v.position, 2)) for v in md.engine.traffic_manager.vehicles if v is not md.agent)
        seen.append((int(md.engine.global_random_seed), lanes, npcs))
        assert env.scenario_seed == k
    assert [s[0] for s in seen] == [5, 5, 5] and seen[0][1] == seen[1][1]
    assert seen[0][2] and seen[0][2] != seen[1][2] and seen[0][2] == seen[2][2]


def test_spawn_variation_draws_the_egos_start_per_scenario_seed(md_env):
    """``metadrive.spawn: {speed, longitude}``: the ego starts moving, further along the start block, with a
    start drawn from the episode's own scenario seed (the same seed, the same start); without it MetaDrive's
    standing start 5 m along the first lane."""
    def starts(spawn, seeds):
        spec = load_scenario("circular", {"traffic_density": 0.0, "metadrive": {"spawn": spawn} if spawn else {}})
        env = md_env(spec, split="eval")
        out = []
        for seed in seeds:
            env.reset(options={"scenario_seed": seed})
            agent = env.metadrive.agent
            out.append((round(agent.speed_km_h, 3), round(float(agent.position[0]), 3)))
        return out

    seeds = [100000, 100003, 100000]
    plain = starts(None, seeds)
    assert plain[0] == plain[1] == plain[2] and plain[0][0] == 0.0
    fixed = starts({"speed": [8.0, 8.0], "longitude": [30.0, 30.0]}, seeds[:1])
    assert fixed[0][0] == pytest.approx(28.8, abs=0.5)  # 8 m/s
    assert fixed[0][1] == pytest.approx(plain[0][1] + 25.0, abs=0.5)  # the start block runs along x from the origin
    drawn = starts({"speed": [0.0, 9.0], "longitude": [5.0, 45.0]}, seeds)
    assert drawn[0] == drawn[2] and drawn[0] != drawn[1]
    assert all(0.0 <= speed <= 9.0 * 3.6 + 0.5 for speed, _ in drawn)


@pytest.mark.parametrize("spawn,match", [
    ("[0.0, 9.0]", "give a mapping"),
    ("{heading: [0.0, 1.0]}", "unknown entry 'heading'"),
    ("{speed: [9.0, 1.0]}", "spawn.speed"),
    ("{longitude: 5.0}", "spawn.longitude"),
])
def test_bad_spawn_variation_names_the_key(spawn, match):
    from mope.config import ConfigError, compose
    from mope.envs.metadrive_backend import spawn_variation
    from mope.envs.scenarios import scenario_from_config

    cfg = compose(["env=metadrive", "scenario=circular", f"++scenarios.circular.metadrive.spawn={spawn}"])
    with pytest.raises(ConfigError, match="scenarios.circular.metadrive.spawn") as err:
        spawn_variation(scenario_from_config(cfg))
    assert match in str(err.value)
