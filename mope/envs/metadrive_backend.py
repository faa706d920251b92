"""MetaDrive backend: the scenarios on MetaDrive 0.4.3, physics only, with no asset download.

MetaDrive's default state observation already is the paper's 259-dim layout
(:mod:`mope.envs.layout`) but for the LiDAR's direction (MetaDrive 0.4.3 numbers its beams
counter-clockwise; they are reordered to run clockwise); this backend adds the scenario's map, the eq. 4 reward with its terms
in ``info``, the shared info keys, and seeding from the scenario's train / eval ranges.

MetaDrive allows one engine per process: build one env per worker process (the TorchRL factory in
:mod:`mope.envs.factory` does), and ``close()`` it before building another in the same process.
"""

from __future__ import annotations

import dataclasses
import logging
import re
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from mope.envs.layout import ACTION_DIM, LIDAR, LIDAR_BEAMS, NAV, OBS_DIM, SEGMENT_KEY, make_info, terminal_reward
from mope.envs.scenarios import ScenarioSpec, choose_scenario_seed
from mope.envs.yielding import HIGHWAY_ONLY, GapAcceptance, lane_points

#: MetaDrive 0.4.3 numbers its LiDAR beams counter-clockwise seen from above (beam k at heading
#: + k·1.5°); the paper's layout is clockwise. Beam k of ours is MetaDrive's beam (240 − k) mod 240.
#: MetaDrive block IDs of the scenario kinds (``Road.block_ID()``).
_BLOCK_KINDS = {"X": "intersection", "C": "circular", "O": "roundabout"}
_CLOCKWISE = np.r_[np.arange(LIDAR.start), LIDAR.start + (-np.arange(LIDAR_BEAMS)) % LIDAR_BEAMS]

_METADRIVE_KEYS = {"map", "destination", "lane_num", "curve_radius", "curve_angle", "num_blocks", "lane_width",
                   "segment_handover", "traffic_follows_ego_destination", "block_local_navigation", "spawn"}
#: The two route checkpoints of the observation's navigation part (mope.envs.layout.NAV).
_CURRENT_CHECKPOINT = slice(NAV.start, NAV.start + 5)
_NEXT_CHECKPOINT = slice(NAV.start + 5, NAV.stop)


def disable_asset_download() -> None:
    """Makes MetaDrive's engine skip its asset check and download.

    In physics-only mode MetaDrive opens no asset file, but its engine calls
    ``BaseEngine.try_pull_asset()`` on first reset, which downloads ``assets.zip`` when
    ``metadrive/assets/`` is missing. mope runs with no network, so the check is replaced by a no-op
    before any engine is built. Rendering with textures (``use_render=True``) would need the assets
    installed by hand (``python -m metadrive.pull_asset``).
    """
    from metadrive.engine.base_engine import BaseEngine

    BaseEngine.try_pull_asset = staticmethod(lambda: None)


def _block_dist_config(spec: ScenarioSpec):
    """MetaDrive's block distribution with this scenario's curve parameters pinned.

    ``circular`` uses a one-block sequence whose curve radius and angle come from the spec; ``urban``
    draws ``num_blocks`` blocks from intersections, curves and roundabouts only.
    """
    from metadrive.component.algorithm.blocks_prob_dist import PGBlockDistConfig
    from metadrive.component.pg_space import BlockParameterSpace, BoxSpace, Parameter, ParameterSpace
    from metadrive.component.pgblock.curve import Curve

    md = spec.metadrive
    space = dict(BlockParameterSpace.CURVE)
    if md.get("curve_radius") is not None:
        lo, hi = md["curve_radius"]
        space[Parameter.radius] = BoxSpace(min=float(lo), max=float(hi))
    if md.get("curve_angle") is not None:
        lo, hi = md["curve_angle"]
        space[Parameter.angle] = BoxSpace(min=float(lo), max=float(hi))

    class PinnedCurve(Curve):
        PARAMETER_SPACE = ParameterSpace(space)

    class ScenarioBlocks(PGBlockDistConfig):
        BLOCK_TYPE_DISTRIBUTION_V2 = {
            **{k: 0.0 for k in PGBlockDistConfig.BLOCK_TYPE_DISTRIBUTION_V2},
            "Curve": 1 / 3,
            "StdInterSection": 1 / 3,
            "Roundabout": 1 / 3,
        }

        @classmethod
        def get_block(cls, block_id: str, version: str = "v2"):
            if block_id == Curve.ID:
                return PinnedCurve
            return super().get_block(block_id, version)

    return ScenarioBlocks


def segment_handover(spec: ScenarioSpec) -> dict[str, float]:
    """``scenarios.<name>.metadrive.segment_handover`` checked: ``{block kind: metres >= 0}``."""
    from mope.config import ConfigError

    raw = spec.metadrive.get("segment_handover") or {}
    key = f"scenarios.{spec.name}.metadrive.segment_handover"
    if not isinstance(raw, Mapping):
        raise ConfigError(f"config key `{key}`: got {raw!r}; give a mapping {{block kind: metres}}, "
                          f"e.g. {{circular: 40.0}}")
    out = {}
    for kind, metres in raw.items():
        if kind not in _BLOCK_KINDS.values():
            raise ConfigError(f"config key `{key}`: unknown block kind {kind!r}; "
                              f"known kinds are {sorted(_BLOCK_KINDS.values())}")
        if isinstance(metres, bool) or not isinstance(metres, (int, float)) or metres < 0:
            raise ConfigError(f"config key `{key}.{kind}`: got {metres!r}; it must be a distance in metres >= 0")
        out[str(kind)] = float(metres)
    return out


def block_local_navigation(spec: ScenarioSpec) -> bool:
    """``scenarios.<name>.metadrive.block_local_navigation`` checked: a bool, false when absent."""
    from mope.config import ConfigError

    value = spec.metadrive.get("block_local_navigation", False)
    if not isinstance(value, bool):
        raise ConfigError(f"config key `scenarios.{spec.name}.metadrive.block_local_navigation`: got {value!r}; "
                          f"give true or false")
    return value


#: ``scenarios.<name>.metadrive.spawn`` keys: the ego's speed at the start (m/s, along its heading) and how far along
#: the start block it starts (m; MetaDrive's own start is 5 m).
_SPAWN_KEYS = ("speed", "longitude")


def spawn_variation(spec: ScenarioSpec) -> dict[str, tuple[float, float]]:
    """``scenarios.<name>.metadrive.spawn`` checked: ``{speed: [lo, hi], longitude: [lo, hi]}`` (each optional;
    empty when absent). Each episode draws both uniformly from its own scenario seed, so an episode is the same
    every time it is played."""
    from mope.config import ConfigError

    raw = spec.metadrive.get("spawn") or {}
    key = f"scenarios.{spec.name}.metadrive.spawn"
    if not isinstance(raw, Mapping):
        raise ConfigError(f"config key `{key}`: got {raw!r}; give a mapping, e.g. {{speed: [0.0, 9.0], longitude: [5.0, 45.0]}}")
    out = {}
    for name, bounds in raw.items():
        if name not in _SPAWN_KEYS:
            raise ConfigError(f"config key `{key}`: unknown entry {name!r}; known entries are {list(_SPAWN_KEYS)}")
        ok = (isinstance(bounds, Sequence) and not isinstance(bounds, str) and len(bounds) == 2
              and all(isinstance(b, (int, float)) and not isinstance(b, bool) for b in bounds))
        if not ok or not 0.0 <= bounds[0] <= bounds[1]:
            raise ConfigError(f"config key `{key}.{name}`: got {bounds!r}; give [low, high] with 0 <= low <= high")
        out[str(name)] = (float(bounds[0]), float(bounds[1]))
    return out


def _route_block(road) -> str:
    """The block a route road belongs to, as ``<index><ID>`` (e.g. ``1X``; ``>`` for the start block):
    the block of its end node, or of its start node on a negative road (MetaDrive's ``Road.block_ID``,
    with the block's index so that two blocks of one kind stay apart)."""
    return _route_block_of_node(road.start_node if road.is_negative_road() else road.end_node)


def metadrive_config(spec: ScenarioSpec, split: str, env_cfg: dict[str, Any]) -> dict[str, Any]:
    """The MetaDrive config dict for a scenario, split and backend options."""
    from mope.config import ConfigError

    md = dict(spec.metadrive)
    unknown = sorted(set(md) - _METADRIVE_KEYS)
    if unknown:
        raise ConfigError(
            f"config key `scenarios.{spec.name}.metadrive`: unknown options {unknown}; "
            f"known options are {sorted(_METADRIVE_KEYS)}"
        )
    seeds = spec.seeds(split)
    level = env_cfg.get("log_level", "WARNING")
    config: dict[str, Any] = dict(
        use_render=False,
        image_observation=False,
        # One map for every episode (spec.map_seed) or one map per episode seed.
        start_seed=seeds.start if spec.map_seed is None else spec.map_seed,
        num_scenarios=seeds.num if spec.map_seed is None else 1,
        traffic_density=spec.traffic_density,
        horizon=spec.horizon,
        decision_repeat=int(env_cfg.get("decision_repeat", 5)),
        log_level=getattr(logging, level) if isinstance(level, str) else int(level),
        block_dist_config=_block_dist_config(spec),
        # eq. 4 is computed by MopeMetaDriveEnv.reward_function from the spec; these keep
        # MetaDrive's own bookkeeping consistent with it.
        driving_reward=spec.reward.c1,
        speed_reward=spec.reward.c2,
        success_reward=spec.reward.success_reward,
        out_of_road_penalty=spec.reward.out_of_road_penalty,
        crash_vehicle_penalty=spec.reward.crash_penalty,
        crash_object_penalty=spec.reward.crash_penalty,
        use_lateral_reward=False,
    )
    from metadrive.component.algorithm.BIG import BigGenerateMethod
    from metadrive.component.map.base_map import BaseMap

    # MetaDrive ignores `map` once `map_config` is given, so the whole map_config is spelled out.
    if spec.kind == "urban" and not md.get("map"):
        generate = (BigGenerateMethod.BLOCK_NUM, int(md.get("num_blocks", 3)))
    else:
        generate = (BigGenerateMethod.BLOCK_SEQUENCE,
                    str(md.get("map") or {"intersection": "X", "circular": "C", "roundabout": "O"}[spec.kind]))
    config["map_config"] = {
        BaseMap.GENERATE_TYPE: generate[0],
        BaseMap.GENERATE_CONFIG: generate[1],
        BaseMap.LANE_NUM: int(md.get("lane_num", 3)),
        BaseMap.LANE_WIDTH: float(md.get("lane_width", 3.5)),
    }
    if md.get("destination"):
        follow = md.get("traffic_follows_ego_destination", False)
        if not isinstance(follow, bool):
            raise ConfigError(f"config key `scenarios.{spec.name}.metadrive.traffic_follows_ego_destination`: "
                              f"got {follow!r}; it must be true or false")
        if follow:
            # Before session 16: MetaDrive gives every vehicle, traffic included, the global
            # vehicle_config, so every traffic vehicle that can reach the ego's exit drives there (on
            # the intersection, the oncoming stream all turns into the ego's exit and none goes
            # straight across its left turn). Kept to reproduce the results measured that way.
            config["vehicle_config"] = dict(destination=str(md["destination"]))
        else:
            # The ego's destination only (MetaDrive merges agent_configs[default_agent] into the ego's
            # vehicle_config and replaces the whole agent_configs, so it starts from MetaDrive's default).
            # Traffic keeps MetaDrive's own routes: a vehicle spawned driving towards the start leaves
            # through the first block, so on the intersection the oncoming stream goes straight
            # across the ego's left turn (the unprotected left turn of paper §IV-A).
            import copy

            from metadrive.constants import DEFAULT_AGENT
            from metadrive.envs.metadrive_env import METADRIVE_DEFAULT_CONFIG

            agents = copy.deepcopy(dict(METADRIVE_DEFAULT_CONFIG["agent_configs"]))
            agents[DEFAULT_AGENT] = {**agents[DEFAULT_AGENT], "destination": str(md["destination"])}
            config["agent_configs"] = agents
    return config


def _make_metadrive_env_class():
    """Defines the MetaDriveEnv subclass lazily, so importing mope does not import MetaDrive."""
    from metadrive.envs.metadrive_env import MetaDriveEnv
    from metadrive.manager.traffic_manager import PGTrafficManager

    class EpisodeSeededTrafficManager(PGTrafficManager):
        """MetaDrive's traffic, seeded by the episode's own seed (``env.mope_traffic_seed``) instead
        of the map's, so that one map (``spec.map_seed``) gets different, reproducible traffic."""

        env = None

        def seed(self, random_seed):
            own = getattr(self.env, "mope_traffic_seed", None)
            super().seed(random_seed if own is None else int(own))

    class MopeMetaDriveEnv(MetaDriveEnv):
        """MetaDriveEnv whose reward is eq. 4 with additive terminal term, terms in ``info``."""

        mope_reward = None  # a RewardSpec, set by MetaDriveDrivingEnv
        #: With ``spec.map_seed``: traffic seeded per episode (``mope_traffic_seed``, set before each
        #: reset) on the one map; off, MetaDrive's own traffic manager, untouched.
        mope_one_map = False
        mope_traffic_seed = None

        def setup_engine(self):
            super().setup_engine()
            if self.mope_one_map:
                manager = EpisodeSeededTrafficManager()
                manager.env = self
                self.engine.update_manager("traffic_manager", manager)

        def reward_function(self, vehicle_id: str):
            vehicle = self.agents[vehicle_id]
            nav = vehicle.navigation
            if vehicle.lane in nav.current_ref_lanes:
                lane, direction = vehicle.lane, 1.0
            else:
                lane = nav.current_ref_lanes[0]
                direction = -1.0 if nav.current_road.is_negative_road() else 1.0
            long_last, _ = lane.local_coordinates(vehicle.last_position)
            long_now, _ = lane.local_coordinates(vehicle.position)
            spec = self.mope_reward
            r_d = spec.c1 * (long_now - long_last) * direction
            if spec.lateral:  # MetaDrive's use_lateral_reward
                _, lateral_now = lane.local_coordinates(vehicle.position)
                r_d *= min(max(1.0 - 2.0 * abs(lateral_now) / nav.get_current_lane_width(), 0.0), 1.0)
            r_s = spec.c2 * (vehicle.speed_km_h / vehicle.max_speed_km_h) * direction
            success = self._is_arrive_destination(vehicle)
            crash = bool(vehicle.crash_vehicle or vehicle.crash_object or vehicle.crash_sidewalk
                         or vehicle.crash_building or vehicle.crash_human)
            out_of_road = self._is_out_of_road(vehicle)
            r_t = terminal_reward(spec, success=success, crash=crash, out_of_road=out_of_road)
            step_info = dict(
                reward_driving=float(r_d),
                reward_speed=float(r_s),
                reward_terminal=float(r_t),
                route_completion=float(nav.route_completion),
            )
            return float(r_d + r_s + r_t), step_info

    return MopeMetaDriveEnv


class MetaDriveDrivingEnv(gym.Env):
    """A mope scenario on MetaDrive, as a gymnasium env.

    ``reset(seed=s)`` seeds the episode sampler; the MetaDrive scenario seed is then drawn from the
    spec's ``split`` range (so any gymnasium seed is valid). ``reset(options={"scenario_seed": k})``
    runs scenario ``k`` exactly (it must lie in the split's range).

    Args:
        spec: the scenario.
        split: ``train`` or ``eval``: which seed range episodes come from.
        env_cfg: backend options (``conf/env/metadrive.yaml``).
    """

    metadata = {"render_modes": ["topdown"]}

    def __init__(self, spec: ScenarioSpec, split: str = "train", env_cfg: dict[str, Any] | None = None,
                 render_mode: str | None = None):
        disable_asset_download()
        self.spec_ = spec
        self.split = split
        self.seed_range = spec.seeds(split)
        self.render_mode = render_mode
        self._config = metadrive_config(spec, split, dict(env_cfg or {}))
        cls = _make_metadrive_env_class()
        self._env = cls(self._config)
        self._env.mope_one_map = spec.map_seed is not None
        self._env.mope_reward = spec.reward
        self.observation_space = gym.spaces.Box(0.0, 1.0, (OBS_DIM,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.scenario_seed: int | None = None
        self._driver = None
        self._route_kinds = None
        self._handover = segment_handover(spec)
        self._block_local = block_local_navigation(spec)
        self._spawn = spawn_variation(spec)

    @property
    def metadrive(self):
        """The wrapped ``MetaDriveEnv`` (for tests and tools that need the simulator itself)."""
        return self._env

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.scenario_seed = scenario_seed = choose_scenario_seed(self.spec_, self.split, self.np_random, options)
        self._driver = None
        self._route_kinds = None
        if self._spawn:
            self._draw_spawn(scenario_seed)
        if self.spec_.map_seed is None:
            obs, info = self._env.reset(seed=scenario_seed)
        else:  # the one map; the episode's seed draws its traffic
            self._env.mope_traffic_seed = scenario_seed
            obs, info = self._env.reset(seed=self.spec_.map_seed)
        out = self._info(info, reset=True)
        return self._observe(obs, out[SEGMENT_KEY]), out

    def _draw_spawn(self, scenario_seed: int) -> None:
        """The ego's start of this episode (``scenarios.<name>.metadrive.spawn``), drawn from its scenario seed."""
        from metadrive.constants import DEFAULT_AGENT

        rng = np.random.default_rng([int(scenario_seed), 0x5BA5])
        ego = self._env.config["agent_configs"][DEFAULT_AGENT]
        if "speed" in self._spawn:
            ego["spawn_velocity"] = [float(rng.uniform(*self._spawn["speed"])), 0.0]
            ego["spawn_velocity_car_frame"] = True
        if "longitude" in self._spawn:
            ego["spawn_longitude"] = float(rng.uniform(*self._spawn["longitude"]))

    def step(self, action):
        obs, reward, terminated, truncated, info = self._env.step(np.asarray(action, dtype=np.float32))
        out = self._info(info)
        # MetaDrive ends the episode on arrival, crash and leaving the road (terminated) and at the
        # horizon (truncated); an episode that ends both ways counts as terminated.
        truncated = bool(truncated) and not bool(terminated)
        return self._observe(obs, out[SEGMENT_KEY]), float(reward), bool(terminated), truncated, out

    @staticmethod
    def _obs(obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs, dtype=np.float32)[_CLOCKWISE]

    def _observe(self, obs: np.ndarray, segment: str) -> np.ndarray:
        """MetaDrive's observation in mope's layout; with ``block_local_navigation``, the route ends at the
        block of the current ``segment`` (:meth:`segment`), as far as the observation shows.

        On the last road of an intersection, curve or roundabout block, MetaDrive's second checkpoint lies
        in the next block. With the option on, while the segment is still that block's kind (not yet
        handed over by ``segment_handover``), it is replaced by the first checkpoint, which is what
        MetaDrive itself reports on a route's last road. An expert trained on a one-block map only ever saw that: on
        ``urban`` the next block's bend (a curve bending the other way, sharper than any turn of the
        junction) reached the intersection expert's input on its last road and drove it off the road
        (experts/README.md, "Session 25"). Off by default: it changes what the ego's policy sees.
        """
        obs = self._obs(obs)
        if self._block_local:
            nav = self._env.agent.navigation
            road, ahead = getattr(nav, "current_road", None), getattr(nav, "next_road", None)
            if road is not None and ahead is not None:
                here = _route_block(road)
                if here != _route_block(ahead) and _BLOCK_KINDS.get(here[-1]) == segment:
                    obs[_NEXT_CHECKPOINT] = obs[_CURRENT_CHECKPOINT]
        return obs

    def _info(self, info: dict, reset: bool = False) -> dict:
        return make_info(
            success=bool(info.get("arrive_dest", False)),
            crash=bool(info.get("crash", False)) or bool(info.get("crash_sidewalk", False)),
            out_of_road=bool(info.get("out_of_road", False)),
            timeout=bool(info.get("max_step", False)) and not info.get("arrive_dest", False),
            route_completion=float(info.get("route_completion", 0.0)),
            reward_driving=0.0 if reset else info["reward_driving"],
            reward_speed=0.0 if reset else info["reward_speed"],
            reward_terminal=0.0 if reset else info["reward_terminal"],
            extra={"scenario_seed": np.int64(self.scenario_seed), SEGMENT_KEY: self.segment()},
        )

    def segment(self) -> str:
        """The scenario kind of the block the ego drives on or towards (:data:`~mope.envs.layout.SEGMENT_KEY`).

        The first block of the route whose kind is an intersection, curve or roundabout, from the
        road the ego is on onwards (a road belongs to the block its end node is in, so the straight
        start block and each block's exit hand over to the next block's kind). Past the last such
        block, the last one.

        ``scenarios.<name>.metadrive.segment_handover`` (``{kind: metres}``) hands a block of that
        kind over to the next block's kind that many metres before it ends (road lengths along each
        road's first lane). E.g. ``{circular: 40.0}`` on urban: the circular expert was trained with
        its destination at the curve's end and speeds up on the exit straight (to ~58 km/h), too fast
        for the roundabout expert's entry (experts/README.md, "The experts as the urban labeler").
        Off by default.
        """
        from metadrive.component.road_network.road import Road

        nav = self._env.agent.navigation
        cps = list(getattr(nav, "checkpoints", None) or [])
        if self._route_kinds is None or self._route_kinds[0] != cps:
            roads = list(zip(cps[:-1], cps[1:]))
            kinds = [_BLOCK_KINDS.get(Road(a, b).block_ID()) for a, b in roads]
            graph = nav.map.road_network.graph
            lengths = [graph[a][b][0].length for a, b in roads] if self._handover else None
            self._route_kinds = (cps, kinds, lengths)
        _, kinds, lengths = self._route_kinds
        road = getattr(nav, "current_road", None)
        k = 0
        if road is not None:
            for i, (a, b) in enumerate(zip(cps[:-1], cps[1:])):
                if (road.start_node, road.end_node) == (a, b):
                    k = i
                    break
        if self._handover and kinds and kinds[k] in self._handover:
            lane = nav.current_lane
            remaining = lengths[k] - float(lane.local_coordinates(self._env.agent.position)[0])
            kind, early = kinds[k], self._handover[kinds[k]]
            while remaining < early and k + 1 < len(kinds) and kinds[k] == kind:
                k += 1
                remaining += lengths[k]
        ahead = [x for x in kinds[k:] if x is not None]
        if ahead:
            return ahead[0]
        behind = [x for x in kinds[:k] if x is not None]
        return behind[-1] if behind else self.spec_.kind

    def scripted_action(self, gap_acceptance: GapAcceptance | None = None) -> np.ndarray:
        """The action MetaDrive's IDM + PID lane-following driver would take now (privileged state).

        Follows the route to the scenario's destination and keeps IDM distance to the car ahead; by
        itself it does not yield at intersections, so it crashes in some episodes with traffic.
        With ``gap_acceptance`` it brakes while a vehicle's route would cross the ego's within that
        rule's time gap (:mod:`mope.envs.yielding`). Used by the demo, by tests, and as a
        demonstrator.
        """
        if self._driver is None:
            from mope.config import ConfigError

            for name in HIGHWAY_ONLY:
                if gap_acceptance is not None and getattr(gap_acceptance, name) > 0:
                    raise ConfigError(f"config key `gap_acceptance.{name}`: highway-env's driver only (MetaDrive's IDM "
                                      "keeps its own distance to traffic); leave it at 0 here")
            self._driver = _scripted_driver(self._env.agent, self.scenario_seed, gap_acceptance)
        action = np.clip(np.asarray(self._driver.act(), dtype=np.float32), -1.0, 1.0)
        if gap_acceptance is not None and gap_acceptance.turn_speed > 0 and self.near_turn(gap_acceptance.turn_approach):
            action[1] = gap_acceptance.turn_throttle(float(action[1]), float(self._env.agent.speed))
        if gap_acceptance is not None and self.must_yield(gap_acceptance):
            action[1] = gap_acceptance.brake
        return action

    def near_turn(self, approach: float) -> bool:
        """Whether the ego is on a junction's turning lane (a curved lane into an intersection block's exit), or
        within ``approach`` m of the end of the road before one on its route."""
        from metadrive.component.lane.circular_lane import CircularLane
        from metadrive.component.road_network.road import Road

        def turning(lane) -> bool:  # a curved lane of a road that belongs to an intersection block
            return (isinstance(lane, CircularLane) and lane.index is not None
                    and _BLOCK_KINDS.get(Road(*lane.index[:2]).block_ID()) == "intersection")

        ego = self._env.agent
        if turning(ego.lane):
            return True
        long, _ = ego.lane.local_coordinates(ego.position)
        return ego.lane.length - long <= approach and any(turning(lane) for lane in ego.navigation.next_ref_lanes or [])

    def must_yield(self, rule: GapAcceptance) -> bool:
        """Whether ``rule`` tells the ego to yield now, from every traffic vehicle's route and speed."""
        ego = self._env.agent
        network = self._env.current_map.road_network
        ego_pos = np.asarray(ego.position, dtype=float)[:2]
        others = [(_vehicle_route_points(v, network, rule.look_ahead), float(v.speed))
                  for v in self._env.engine.traffic_manager.vehicles
                  if v is not ego and np.linalg.norm(np.asarray(v.position, dtype=float)[:2] - ego_pos) <= rule.radius]
        if rule.roundabout_path_width > 0 and _entering_roundabout(ego):
            rule = dataclasses.replace(rule, path_width=rule.roundabout_path_width)
        return rule.conflict(_vehicle_route_points(ego, network, rule.look_ahead), float(ego.speed), ego_pos, others)

    def render(self):
        """A top-down RGB frame (MetaDrive's 2-D renderer; needs no assets)."""
        return self._env.render(mode="topdown", window=False, screen_size=(400, 400))

    def close(self):
        if getattr(self, "_env", None) is not None:
            self._env.close()
            self._env = None


def _scripted_driver(vehicle, seed: int, rule: GapAcceptance | None):
    """MetaDrive's IDM + PID driver for ``vehicle``; with ``rule.pursuit`` it steers by pure pursuit instead of the
    PID, and with ``rule.roundabout_speed`` it keeps that speed on a roundabout's roads (see
    :class:`~mope.envs.yielding.GapAcceptance` for these and the session-41 options that refine them)."""
    import math

    from metadrive.component.lane.circular_lane import CircularLane
    from metadrive.policy.idm_policy import IDMPolicy
    from metadrive.utils.math import wrap_to_pi

    if rule is None or (rule.pursuit <= 0 and rule.roundabout_speed <= 0 and rule.alongside_guard <= 0
                        and rule.roundabout_right_lane <= 0):
        return IDMPolicy(vehicle, random_seed=seed)

    class Driver(IDMPolicy):
        def steering_control(self, target_lane) -> float:
            if rule.pursuit <= 0:
                return super().steering_control(target_lane)
            ego = self.control_object
            pos = np.asarray(ego.position, dtype=float)[:2]
            long, lat = target_lane.local_coordinates(ego.position)
            ahead = max(rule.pursuit_min, rule.pursuit * float(ego.speed), rule.lane_change_lookahead * abs(lat))
            lane, s = _lane_ahead(ego, target_lane, long + ahead)
            outside = 0.0
            if rule.curve_compensation > 0 and isinstance(lane, CircularLane):
                # pure pursuit's steady cut of an arc of radius R at look-ahead L is about L^2 / 2R; a positive
                # lateral coordinate is to the right, the outside of a clockwise (right-hand) arc is to the left
                outside = rule.curve_compensation * lane.direction * ahead ** 2 / (2.0 * lane.radius)
            d = np.asarray(lane.position(s, outside), dtype=float)[:2] - pos
            alpha = wrap_to_pi(math.atan2(d[1], d[0]) - ego.heading_theta)
            wheelbase = float(ego.FRONT_WHEELBASE + ego.REAR_WHEELBASE)
            delta = math.atan2(2.0 * wheelbase * math.sin(alpha), max(float(np.linalg.norm(d)), 1e-3))
            return float(np.clip(delta / math.radians(ego.max_steering), -1.0, 1.0))

        def lane_change_policy(self, all_objects):
            ego = self.control_object
            lanes = list(ego.navigation.current_ref_lanes or [])
            following = list(ego.navigation.next_ref_lanes or [])
            if (rule.roundabout_right_lane <= 0 or self.routing_target_lane not in lanes
                    or (following and len(following) < len(lanes))  # the IDM's own lane choice for a lane drop
                    or not (_roundabout_road(ego.lane_index)
                            or (rule.right_lane_from_entry <= 0 and any(_roundabout_road(x.index) for x in following)))):
                return super().lane_change_policy(all_objects)
            # on and before a roundabout: keep right (see GapAcceptance.roundabout_right_lane)
            from metadrive.policy.idm_policy import FrontBackObjects

            around = FrontBackObjects.get_find_front_back_objs(all_objects, self.routing_target_lane, ego.position,
                                                               self.MAX_LONG_DIST, lanes)
            self.target_speed = self.NORMAL_SPEED
            k = lanes.index(self.routing_target_lane)
            if (k + 1 < len(lanes) and around.right_back_min_distance() >= self.SAFE_LANE_CHANGE_DISTANCE
                    and around.right_front_min_distance() >= 5):
                return around.right_front_object(), around.right_front_min_distance(), lanes[k + 1]
            return around.front_object(), around.front_min_distance(), self.routing_target_lane

        def acceleration(self, front_obj, dist_to_front) -> float:
            ego = self.control_object
            on_ring = _roundabout_road(ego.lane_index)
            before = not on_ring and any(_roundabout_road(x.index) for x in ego.navigation.next_ref_lanes or [])
            if rule.alongside_guard > 0 and (on_ring or before):
                front_obj, dist_to_front = _alongside(ego, self.engine.traffic_manager.vehicles, rule.alongside_guard,
                                                      front_obj, dist_to_front)
            limit = None
            if rule.roundabout_speed > 0 and on_ring:
                limit = rule.roundabout_speed
            elif rule.roundabout_speed > 0 and rule.roundabout_decel > 0 and before:
                long, _ = ego.lane.local_coordinates(ego.position)
                limit = math.sqrt(rule.roundabout_speed ** 2 + 2.0 * rule.roundabout_decel * max(ego.lane.length - long, 0.0))
            if limit is None:
                return super().acceleration(front_obj, dist_to_front)
            # lane_change_policy resets target_speed on every step, so the limit is applied here
            saved, self.target_speed = self.target_speed, min(self.target_speed, limit * 3.6)
            try:
                return super().acceleration(front_obj, dist_to_front)
            finally:
                self.target_speed = saved

    return Driver(vehicle, random_seed=seed)


def _roundabout_node(node) -> bool:
    """Whether a road node belongs to a roundabout block."""
    return _BLOCK_KINDS.get(_route_block_of_node(node)[-1:]) == "roundabout"


def _roundabout_road(index) -> bool:
    """Whether a lane index's road touches a roundabout block (its ring, or the entry / exit roads that end or start
    there)."""
    return index is not None and any(_roundabout_node(n) for n in index[:2])


def _entering_roundabout(vehicle) -> bool:
    """Whether ``vehicle`` is on the road before a roundabout on its route or on an entry road, not yet on the ring."""
    index = vehicle.lane_index
    if _roundabout_road(index):
        return not all(_roundabout_node(n) for n in index[:2])
    return any(_roundabout_road(x.index) for x in vehicle.navigation.next_ref_lanes or [])


def _alongside(ego, vehicles, behind: float, front_obj, dist_to_front):
    """The IDM's car ahead and its distance, with any vehicle in a neighbouring lane (1.5-5 m to the side) from
    ``behind`` m behind the ego to 8 m ahead of it taken as the car ahead when nearer."""
    import math

    h = np.array([math.cos(ego.heading_theta), math.sin(ego.heading_theta)])
    pos = np.asarray(ego.position, dtype=float)[:2]
    for v in vehicles:
        if v is ego:
            continue
        d = np.asarray(v.position, dtype=float)[:2] - pos
        forward, side = float(d @ h), float(h[0] * d[1] - h[1] * d[0])
        if -behind < forward < 8.0 and 1.5 < abs(side) < 5.0 and (front_obj is None or max(forward, 1.0) < dist_to_front):
            front_obj, dist_to_front = v, max(forward, 1.0)
    return front_obj, dist_to_front


def _route_block_of_node(node: str) -> str:
    """``<index><ID>`` of the block a road node belongs to (e.g. ``3O``); ``>`` for the start block's nodes."""
    match = re.match(r"-?(\d+[A-Za-z$])", str(node))
    return match.group(1) if match else ">"


def _lane_ahead(vehicle, lane, s: float):
    """``(lane, s')``: the lane and position on it ``s`` m along ``lane``; past its end, on the lane of the vehicle's
    route that continues it (the lane's end when none does)."""
    if s <= lane.length:
        return lane, s
    nav = vehicle.navigation
    nxt = [x for x in list(nav.next_ref_lanes or []) + list(nav.current_ref_lanes or []) if lane.is_previous_lane_of(x)]
    if not nxt:
        return lane, lane.length
    return nxt[0], min(s - lane.length, nxt[0].length)


def _vehicle_route_points(vehicle, road_network, length: float) -> np.ndarray:
    """``(n, 2)`` points 1 m apart along a MetaDrive vehicle's route ahead of it: its lane, then the
    lanes of the next roads on its navigation's checkpoints (same lane index where the road has it)."""
    lane = vehicle.lane
    lanes = [(lane, float(lane.local_coordinates(vehicle.position)[0]))]
    checkpoints = list(getattr(getattr(vehicle, "navigation", None), "checkpoints", None) or [])
    index = getattr(vehicle, "lane_index", None)
    roads = list(zip(checkpoints[:-1], checkpoints[1:]))
    if index is not None and (index[0], index[1]) in roads:
        for a, b in roads[roads.index((index[0], index[1])) + 1:]:
            here = road_network.graph.get(a, {}).get(b)
            if not here:
                break
            lanes.append((here[min(index[2], len(here) - 1)], 0.0))
    return lane_points(lanes, length, np.asarray(vehicle.position, dtype=float))
